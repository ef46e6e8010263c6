"""`sadgs bench synthetic` on `sadgs batch`'s runner, through the installed command: with real Ray started
locally its seeds, failure scenes and cells run as Ray tasks and give the numbers of a run in this process; a
rerun skips every task without starting Ray; a task that fails is reported with its message, the cells that
need it are not run, the others complete, and a rerun after the fix completes the rest."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from helpers.batch_scenes import write_tiny_spec

pytestmark = pytest.mark.slow  # end-to-end runs: left out of the fast tier (-m "not slow")

SADGS = str(Path(sys.executable).parent / "sadgs")
TINY = ("--seeds", "2", "--failures", "bleeding", "--runtime.threads", "1", "--geometry.iterations", "10",
        "--semantic.iterations", "10")


def bench(spec: Path, out: Path, *args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([SADGS, "bench", "synthetic", "--out", str(out), "--spec", str(spec), *TINY, *args],
                          capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def spec(tmp_path_factory) -> Path:
    return write_tiny_spec(tmp_path_factory.mktemp("bench_spec") / "tiny.yaml")


def test_bench_on_ray_matches_the_sequential_bench_and_a_rerun_skips_every_task(spec, tmp_path):
    pytest.importorskip("ray")
    variants = ("--variants", "SAD+GSFL")
    ray = bench(spec, tmp_path / "ray", *variants, "--ray", "local", "--max-parallel", "2")
    assert ray.returncode == 0, ray.stderr
    sequential = bench(spec, tmp_path / "seq", *variants)
    assert sequential.returncode == 0, sequential.stderr
    on_ray, in_process = (json.loads((tmp_path / d / "bench.json").read_text()) for d in ("ray", "seq"))
    assert on_ray["per_seed"] == in_process["per_seed"]
    assert set(on_ray["per_seed"]["bleeding"]) == {"0", "1"}
    assert set(on_ray["tasks"]) == {"seed 0", "seed 1", "seed 0: bleeding", "seed 1: bleeding",
                                    *(f"seed {k}: bleeding: {v}" for k in (0, 1) for v in variants[1:])}
    assert all(t["status"] == "complete" and t["attempts"] == 1 for t in on_ray["tasks"].values())
    cell = tmp_path / "ray" / "seed_0" / "failures" / "bleeding" / "variants" / "sad_gsfl"
    assert on_ray["tasks"]["seed 0: bleeding: SAD+GSFL"]["run"] == str(cell) and (cell / "geometry").is_symlink()
    for log in (tmp_path / "ray" / "seed_0.log", cell.parent / "sad_gsfl.log"):  # each task's output, in its own log
        assert "attempt 1, pid " in log.read_text()

    again = bench(spec, tmp_path / "ray", *variants, "--ray", "local")
    assert again.returncode == 0, again.stderr
    rerun = json.loads((tmp_path / "ray" / "bench.json").read_text())
    assert all(t["skipped"] for t in rerun["tasks"].values()) and rerun["per_seed"] == on_ray["per_seed"]
    assert "sadgs: Ray started on this machine" in ray.stderr
    assert "complete, skipped" in again.stderr and "sadgs: Ray started" not in again.stderr  # no work, no Ray


def test_a_failed_task_is_reported_its_cells_are_not_run_and_a_rerun_completes(spec, tmp_path):
    out = tmp_path / "b"
    blocker = out / "seed_1" / "failures" / "bleeding" / "scene"
    blocker.parent.mkdir(parents=True)
    blocker.write_text("not a scene")
    done = bench(spec, out, "--variants", "SAD only", "--retries", "0")
    assert done.returncode == 1
    assert f"seed 1: bleeding: failed ({blocker}: exists and is not a folder" in done.stderr
    assert "seed 1: bleeding: SAD only: not run: seed 1: bleeding is failed" in done.stderr
    assert "rerun the same command to retry them" in done.stderr
    result = json.loads((out / "bench.json").read_text())
    assert set(result["failed"]) == {"seed 1: bleeding", "seed 1: bleeding: SAD only"}
    assert set(result["per_seed"]["bleeding"]) == {"0"}
    assert result["summary"]["bleeding"]["SAD only"]["miou"]["seeds"] == 1
    assert "## Tasks that did not complete" in (out / "bench.md").read_text()

    blocker.unlink()
    again = bench(spec, out, "--variants", "SAD only", "--retries", "0")
    assert again.returncode == 0, again.stderr
    result = json.loads((out / "bench.json").read_text())
    assert result["failed"] == {} and set(result["per_seed"]["bleeding"]) == {"0", "1"}
    assert result["tasks"]["seed 0: bleeding: SAD only"]["skipped"]
    assert not result["tasks"]["seed 1: bleeding: SAD only"]["skipped"]


def test_bench_refuses_parallel_flags_without_ray_before_any_work(spec, tmp_path):
    done = bench(spec, tmp_path / "b", "--max-parallel", "2")
    assert done.returncode != 0
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "--max-parallel 2: tasks run one after another without --ray" in lines[0]
    done = bench(spec, tmp_path / "b", "--cpus-per-task", "2")
    assert done.returncode != 0 and "--cpus-per-task 2: reserves cores for Ray tasks" in done.stderr
    assert not (tmp_path / "b").exists()


def test_a_failed_seed_marks_its_failure_scenes_and_cells_not_run(spec, tmp_path):
    out = tmp_path / "b"
    blocker = out / "seed_0" / "scene"
    blocker.parent.mkdir(parents=True)
    blocker.write_text("not a scene")
    done = bench(spec, out, "--seeds", "1", "--variants", "SAD only")
    assert done.returncode == 1
    assert f"seed 0: failed ({blocker}: exists and is not a folder" in done.stderr
    result = json.loads((out / "bench.json").read_text())
    assert result["failed"] == {"seed 0": result["failed"]["seed 0"],
                                "seed 0: bleeding": "not run: seed 0 is failed",
                                "seed 0: bleeding: SAD only": "not run: seed 0: bleeding is failed"}
    assert result["per_seed"] == {"bleeding": {}}
