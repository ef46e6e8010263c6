import importlib.metadata
import os
import subprocess
import sys
from pathlib import Path

from sadgs.cli import COMMANDS


SADGS = str(Path(sys.executable).parent / "sadgs")


def doctor(env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([SADGS, "doctor"], capture_output=True, text=True, timeout=300,
                          env={**os.environ, **(env or {})})


def test_doctor_proves_every_installed_route_and_names_versions():
    """With the test extras installed every route runs: its ok line names the package version and what was
    built (the sam2 line only after a random SAM2 segmented an image through sadgs's generator)."""
    import torch

    result = doctor()
    assert result.returncode == 0, result.stdout + result.stderr
    lines = {line.split()[1]: line for line in result.stdout.splitlines() if line[:3] in ("ok ", "-- ")}
    assert lines["torch"].startswith(f"ok  torch {torch.__version__}")
    for module, distribution in [("sam2", "sam2"), ("open_clip", "open-clip-torch"), ("transformers", "transformers"),
                                 ("gsplat", "gsplat"), ("viser", "viser"), ("ray", "ray")]:
        assert lines[module].startswith(f"ok  {module} {importlib.metadata.version(distribution)}"), lines[module]
    assert "segmented a 32-px image" in lines["sam2"]


def test_doctor_flags_a_route_that_does_not_run_in_one_line(tmp_path):
    """A `ray` that imports but lacks the API sadgs calls (a package of that name shadowing the real one)."""
    (tmp_path / "ray").mkdir()
    (tmp_path / "ray" / "__init__.py").write_text("")
    result = doctor({"PYTHONPATH": str(tmp_path)})
    assert result.returncode == 1, result.stdout + result.stderr
    (line,) = [line for line in result.stdout.splitlines() if line.startswith("--  ray ")]
    assert f"ray {importlib.metadata.version('ray')}" in line and "does not run with torch" in line
    assert "ray has no ray.remote" in line and "constraints.txt" in line


def test_unknown_command_fails():
    result = subprocess.run([sys.executable, "-m", "sadgs", "no-such-stage"], capture_output=True, text=True)
    assert result.returncode != 0


def test_every_command_imports():
    from sadgs.cli import _load

    for spec, _ in COMMANDS.values():
        cls = _load(spec)
        assert callable(getattr(cls, "run"))
