"""`sadgs view` as a user runs it: a subprocess that prints the URL and serves viser's page, one-line errors
for a taken port or a folder that is not a run, a warning for a non-loopback host, Ctrl-C to stop."""

from __future__ import annotations

import signal
import socket
import subprocess
import sys
import time
import urllib.request

import pytest

from sadgs.cli import COMMANDS, main


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def test_view_is_a_command():
    assert COMMANDS["view"][0] == "sadgs.viewer.command:ViewCommand"


def test_a_taken_port_and_a_folder_that_is_not_a_run_are_one_line_errors(demo_run, tmp_path, capsys):
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen(1)
        port = taken.getsockname()[1]
        with pytest.raises(SystemExit) as exit_code:
            main(["view", str(demo_run), "--port", str(port)])
    assert exit_code.value.code == 2
    assert capsys.readouterr().err.splitlines() == [
        f"sadgs: error: --port {port}: 127.0.0.1:{port} is already in use (stop the program using it, "
        f"or pass another --port, e.g. --port {port + 1})"]
    with pytest.raises(SystemExit) as exit_code:
        main(["view", str(tmp_path)])
    error = capsys.readouterr().err.splitlines()
    assert exit_code.value.code == 2 and len(error) == 1 and "not a run folder (no config.json)" in error[0]


def test_view_prints_the_url_serves_the_page_and_stops_on_ctrl_c(rgb_only_run):
    port = free_port()
    process = subprocess.Popen([sys.executable, "-m", "sadgs", "view", str(rgb_only_run), "--host", "0.0.0.0",
                                "--port", str(port)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        lines = []
        deadline = time.monotonic() + 90
        while not any("open http" in line for line in lines):
            assert time.monotonic() < deadline and process.poll() is None, (lines, process.stderr.read())
            lines.append(process.stdout.readline())
        assert any("RGB only: the semantic stage's outputs are missing" in line for line in lines)
        assert f"open http://localhost:{port}/ (Ctrl-C stops)" in lines[-1]
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=30) as page:
            assert page.status == 200 and b"<html" in page.read().lower()
    finally:
        process.send_signal(signal.SIGINT)
        _, stderr = process.communicate(timeout=60)
    assert process.returncode == 130
    warning = [line for line in stderr.splitlines() if line.startswith("sadgs: warning:")]
    assert warning == [warning[0]] and "--host 0.0.0.0: the viewer has no login" in warning[0]
