import subprocess
import sys

from sadgs.cli import COMMANDS


def test_doctor_runs():
    result = subprocess.run([sys.executable, "-m", "sadgs", "doctor"], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert "torch" in result.stdout


def test_unknown_command_fails():
    result = subprocess.run([sys.executable, "-m", "sadgs", "no-such-stage"], capture_output=True, text=True)
    assert result.returncode != 0


def test_every_command_imports():
    from sadgs.cli import _load

    for spec, _ in COMMANDS.values():
        cls = _load(spec)
        assert callable(getattr(cls, "run"))
