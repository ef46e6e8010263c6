"""benchmarks/geometry.py, the script that compares commits' geometry: with --deterministic its PSNR and Gaussian
count are the same run to run, so two commits' numbers differ only where their training does."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[2] / "benchmarks" / "geometry.py"


def _benchmark(scene: Path, *flags: str, iterations: int = 40) -> dict:
    done = subprocess.run(
        [sys.executable, str(SCRIPT), "--data", str(scene), "--iterations", str(iterations), "--device", "cpu",
         "--backend", "cpu", "--threads", "2", *flags],
        capture_output=True, text=True, check=True,
    )
    return json.loads(done.stdout.strip().splitlines()[-1])


def test_deterministic_benchmark_repeats_its_psnr_and_gaussian_count(tiny_scene: Path):
    # Identical test PSNR after 40 iterations means identical gradients at every step (the count follows from
    # them). Without --deterministic, two runs on bird at downscale 8 on 2 threads differ after the first step.
    first, second = _benchmark(tiny_scene, "--deterministic"), _benchmark(tiny_scene, "--deterministic")
    assert first["deterministic"] is True and first["torch_threads"] == 2 and first["backend"] == "cpu"
    keys = ("psnr", "ssim", "n_gaussians")
    assert [first[k] for k in keys] == [second[k] for k in keys]


def test_benchmark_records_that_it_was_not_deterministic(tiny_scene: Path):
    assert _benchmark(tiny_scene, iterations=1)["deterministic"] is False
