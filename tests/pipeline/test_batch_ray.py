"""`sadgs batch` with real Ray started locally, through the installed `sadgs` command.

Three tiny synthetic scenes (40×30, 10 views, 10 geometry and semantic iterations through per-scene
overrides) and a scene whose data path is broken: the broken one is failed with its message, the others
complete with the metrics of a sequential run; a rerun skips every complete scene. A worker killed
(SIGKILL) while its scene trains geometry is retried and the retry resumes from the geometry checkpoint.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from helpers.batch_scenes import TINY_ITERATIONS, tiny_scene, write_tiny_spec

pytest.importorskip("ray")

pytestmark = pytest.mark.slow  # end-to-end runs: left out of the fast tier (-m "not slow")

SADGS = str(Path(sys.executable).parent / "sadgs")
METRICS = ("miou", "loc_acc", "psnr")


@pytest.fixture(scope="module")
def scenes(tmp_path_factory) -> list[Path]:
    root = tmp_path_factory.mktemp("batch_scenes")
    spec = write_tiny_spec(root / "tiny.yaml")
    return [tiny_scene(spec, seed, root / f"scene_{seed}") for seed in range(3)]


def write_manifest(path: Path, scenes: list[dict], **defaults) -> Path:
    path.write_text(yaml.safe_dump({"defaults": {"preset": "demo", "runtime": {"threads": 1}, **defaults},
                                    "scenes": scenes}))
    return path


def sadgs(*args: str, timeout: float = 240) -> subprocess.CompletedProcess:
    return subprocess.run([SADGS, *map(str, args)], capture_output=True, text=True, timeout=timeout)


def summary(out: Path) -> dict:
    return json.loads((out / "summary.json").read_text())


def test_ray_batch_fails_the_broken_scene_matches_sequential_and_skips_on_rerun(scenes, tmp_path):
    import torch

    entries = [{"name": n, "data": str(s), "overrides": TINY_ITERATIONS} for n, s in zip("abc", scenes)]
    entries[2]["overrides"] = {"geometry": {"iterations": 12}, "semantic": {"iterations": 10}}
    entries.append({"name": "broken", "data": str(tmp_path / "nowhere")})
    cuda_scene = not torch.cuda.is_available()
    if cuda_scene:  # this machine's local Ray has no GPU: a scene that asks for one is reported, not queued
        entries.append({"name": "gpu", "data": str(scenes[0]),
                        "overrides": {**TINY_ITERATIONS, "runtime": {"device": "cuda"}}})
    manifest = write_manifest(tmp_path / "batch.yaml", entries)

    out = tmp_path / "ray"
    done = sadgs("batch", manifest, "--out", out, "--ray", "local", "--max-parallel", "2")
    assert done.returncode == 1, done.stderr
    result = summary(out)
    scenes_of = result["scenes"]
    assert [scenes_of[n]["status"] for n in "abc"] == ["complete"] * 3
    broken = scenes_of["broken"]
    assert broken["status"] == "failed" and broken["error"] == (
        f"scenes[3] (broken): data {tmp_path / 'nowhere'}: scene folder not found (fix its data path in the manifest)")
    assert f"sadgs batch: broken: failed: {broken['error']}" in done.stderr
    if cuda_scene:
        assert scenes_of["gpu"]["status"] == "failed" and "needs a GPU and the Ray cluster has none" in scenes_of["gpu"]["error"]
        assert not (out / "gpu").exists()
    for name in "abc":
        record, run = scenes_of[name], out / name
        assert record["attempts"] == 1 and not record["skipped"] and record["miou"] is not None
        report = json.loads((run / "report.json").read_text())
        assert record["miou"] == report["semantic"]["miou"] and record["psnr"] == report["geometry"]["psnr"]
        assert record["queries"] == report["semantic"]["queries"] == report["eval"]["lerf-ovs"]["pairs"] > 0
        recorded = json.loads((run / "config.json").read_text())
        assert recorded["geometry"]["iterations"] == (12 if name == "c" else 10)
        assert recorded["runtime"]["threads"] == 1 and recorded["evaluation"]["frames"] == "test"
        assert "sadgs run: [4/4] eval-lerf-ovs: done" in (out / f"{name}.log").read_text()
    mean = result["mean"]
    assert mean["complete"] == 3 and mean["miou"] == pytest.approx(sum(scenes_of[n]["miou"] for n in "abc") / 3)
    pooled = sum(scenes_of[n]["miou"] * scenes_of[n]["queries"] for n in "abc") / sum(scenes_of[n]["queries"] for n in "abc")
    assert result["headline"]["scene_mean"]["miou"] == mean["miou"] and result["headline"]["scene_mean"]["scenes"] == 3
    assert result["headline"]["query_mean"]["miou"] == pytest.approx(pooled)
    table = (out / "summary.md").read_text()
    assert re.search(r"^\| a \| complete \| \d+\.\d \|", table, re.M) and "| broken | failed |" in table
    assert (out / "summary_miou.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    sequential = tmp_path / "sequential"
    alone = sadgs("batch", manifest, "--out", sequential)
    assert alone.returncode == 1, alone.stderr
    for name in "abc":
        assert {k: summary(sequential)["scenes"][name][k] for k in METRICS} == {k: scenes_of[name][k] for k in METRICS}

    manifests = {name: (out / name / "manifest.json").read_bytes() for name in "abc"}
    again = sadgs("batch", manifest, "--out", out, "--ray", "local", "--max-parallel", "2")
    assert again.returncode == 1
    for name in "abc":
        assert f"sadgs batch: {name}: complete, skipped" in again.stderr
        assert summary(out)["scenes"][name]["skipped"] and (out / name / "manifest.json").read_bytes() == manifests[name]
        assert {k: summary(out)["scenes"][name][k] for k in METRICS} == {k: scenes_of[name][k] for k in METRICS}


def wait_for(condition, proc: subprocess.Popen, timeout: float = 600.0) -> None:
    deadline = time.time() + timeout
    while not condition():
        if proc.poll() is not None:
            raise AssertionError(f"sadgs batch ended early: {proc.communicate()}")
        if time.time() > deadline:
            proc.kill()
            raise AssertionError("timed out waiting for the scene to train")
        time.sleep(0.05)


LONG_GEOMETRY = {"geometry": {"iterations": 600, "checkpoint_every": 5}, "semantic": {"iterations": 10}}
"""The killed worker's scene: it is killed at its first checkpoint (595 iterations still to go), its retry
finishes the run."""
ENDLESS_GEOMETRY = {"geometry": {"iterations": 10_000_000, "checkpoint_every": 5}, "semantic": {"iterations": 10}}
"""The Ctrl-C test's scene: far more iterations than the test ever waits for, so every interrupt lands with
work left, however fast the machine."""


def test_a_killed_worker_is_retried_and_resumes_from_its_checkpoint(scenes, tmp_path):
    manifest = write_manifest(tmp_path / "batch.yaml", [{"name": "k", "data": str(scenes[0]), "overrides": LONG_GEOMETRY}])
    out = tmp_path / "out"
    log = out / "k.log"
    proc = subprocess.Popen([SADGS, "batch", str(manifest), "--out", str(out), "--ray", "local"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    wait_for(lambda: (out / "k" / "geometry" / "checkpoint.pt").is_file() and log.is_file(), proc)
    pid = int(re.search(r"attempt 1, pid (\d+)", log.read_text()).group(1))
    assert pid != proc.pid
    os.kill(pid, signal.SIGKILL)
    stdout, stderr = proc.communicate(timeout=240)
    assert proc.returncode == 0, stderr
    assert "sadgs batch: k: attempt 1 failed (its Ray worker died" in stderr
    record = summary(out)["scenes"]["k"]
    assert record["status"] == "complete" and record["attempts"] == 2
    second = log.read_text().split("attempt 2, pid ")[1]
    assert "sadgs run: [1/4] geometry: resuming" in second and "[4/4] eval-lerf-ovs: done" in second
    manifest_stages = json.loads((out / "k" / "manifest.json").read_text())["stages"]
    assert manifest_stages["geometry"]["metrics"]["iterations"] == LONG_GEOMETRY["geometry"]["iterations"]


def interrupt(proc: subprocess.Popen) -> str:
    """Ctrl-C as a user sends it (again, if Python dropped one that landed in a __del__); returns stderr."""
    for _ in range(5):
        proc.send_signal(signal.SIGINT)
        try:
            return proc.communicate(timeout=20)[1]
        except subprocess.TimeoutExpired:
            continue
    return proc.communicate(timeout=120)[1]


def test_ctrl_c_stops_cleanly_and_a_rerun_continues(scenes, tmp_path):
    """Ctrl-C on `sadgs batch --ray local` kills the scene's worker, leaves its stage resumable and exits 130;
    the batch rerun without Ray resumes the scene from that checkpoint and is interrupted in turn (the stage is
    marked interrupted, its checkpoint written at the interrupt); the next rerun resumes from that one."""
    import torch

    manifest = write_manifest(tmp_path / "batch.yaml", [{"name": "k", "data": str(scenes[1]), "overrides": ENDLESS_GEOMETRY}])
    out = tmp_path / "out"
    log = out / "k.log"
    checkpoint = out / "k" / "geometry" / "checkpoint.pt"
    command = [SADGS, "batch", str(manifest), "--out", str(out)]
    proc = subprocess.Popen([*command, "--ray", "local"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    wait_for(lambda: checkpoint.is_file() and log.is_file(), proc)
    pid = int(re.search(r"attempt 1, pid (\d+)", log.read_text()).group(1))
    stderr = interrupt(proc)
    assert proc.returncode == 130, stderr
    assert stderr.strip().endswith("sadgs: interrupted (rerun the same command to continue)")
    assert summary(out)["scenes"]["k"]["status"] == "interrupted"
    deadline = time.time() + 30
    while Path(f"/proc/{pid}").exists() and time.time() < deadline:  # the cancelled worker is gone
        time.sleep(0.1)
    assert not Path(f"/proc/{pid}").exists()

    def geometry() -> dict:
        return json.loads((out / "k" / "manifest.json").read_text())["stages"]["geometry"]

    def step() -> int:
        return int(torch.load(checkpoint, weights_only=True)["step"])

    killed = geometry()
    assert killed["status"] == "running"  # as a killed process leaves it: resumable from its checkpoint
    killed_at = step()
    for attempt in ("second", "third"):
        proc = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        before = geometry()["started"]
        wait_for(lambda: geometry()["started"] != before and geometry()["status"] == "running", proc)
        wait_for(lambda: step() > killed_at, proc)  # it resumed, and trained past where it was stopped
        stderr = interrupt(proc)
        assert proc.returncode == 130, (attempt, stderr)
        assert summary(out)["scenes"]["k"]["status"] == "interrupted" and geometry()["status"] == "interrupted"
        runs = log.read_text().split("sadgs run: [1/4] geometry: ")
        assert runs[-1].startswith("resuming"), (attempt, runs[-1][:200])
        assert step() > killed_at
        killed_at = step()
