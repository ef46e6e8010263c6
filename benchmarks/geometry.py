"""Benchmark the geometry stage: train on a scene and print one JSON object.

    python benchmarks/geometry.py --data ../shared/data/bird --downscale 2 --iterations 3000

Keys: iterations, wall_s (the whole stage: loading, training, evaluation), train_s, it_per_s (training
only), n_gaussians, psnr, ssim (held-out views), plus cpu_s (process CPU time: on a shared machine the
steadier figure), the resolution, device, backend, torch threads, deterministic and the 1-minute load average
before and after. Uses the `paper` preset (3DGS defaults) with the given number of iterations; --device,
--backend, --threads and --deterministic are the run's `runtime` section (`sadgs.runtime`).

Without --deterministic (the `paper` preset's default) the cpu backend's backward sums its tiles in whatever
order its threads take them, so on 2 threads two runs differ from the first step and densification amplifies
it: two runs of one commit on bird at --downscale 4 --iterations 1000 gave 24.77 and 24.40 dB, 11,393 and
11,153 Gaussians. To compare two commits' PSNR and Gaussian count, pass --deterministic and the same --threads
on both (or --threads 1).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import tempfile
import time
from pathlib import Path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, required=True, help="scene folder")
    parser.add_argument("--downscale", type=int, default=1)
    parser.add_argument("--iterations", type=int, default=3000)
    parser.add_argument("--device", default="auto", help="auto, cpu, cuda or cuda:N")
    parser.add_argument("--backend", default="auto", choices=["auto", "torch", "cpu", "gsplat"])
    parser.add_argument("--threads", type=int, default=0, help="CPU threads (0 = torch's default)")
    parser.add_argument("--deterministic", action="store_true",
                        help="fixed-order gradient sums: the same PSNR and Gaussian count run to run (fixed threads)")
    parser.add_argument("--preset", default="paper", choices=["paper", "demo"])
    parser.add_argument("--out", type=Path, default=None, help="run folder to keep (default: a temporary one)")
    args = parser.parse_args()

    import torch

    from sadgs.config import preset
    from sadgs.geometry.stage import run_geometry
    from sadgs.runtime import start_runtime

    cfg = preset(args.preset)
    cfg = dataclasses.replace(
        cfg,
        runtime=dataclasses.replace(cfg.runtime, device=args.device, backend=args.backend, threads=args.threads,
                                    deterministic=args.deterministic or cfg.runtime.deterministic),
        data=dataclasses.replace(cfg.data, downscale=args.downscale),
        geometry=dataclasses.replace(cfg.geometry, iterations=args.iterations, checkpoint_every=0),
    )
    runtime = start_runtime(cfg.runtime)
    load_before = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as tmp:
        out = args.out or Path(tmp) / "run"
        start, cpu_start = time.perf_counter(), time.process_time()
        metrics = run_geometry(args.data, out, cfg, runtime)
        wall, cpu = time.perf_counter() - start, time.process_time() - cpu_start
    result = {
        "iterations": metrics["iterations"],
        "wall_s": round(wall, 2),
        "train_s": metrics["train_seconds"],
        "cpu_s": round(cpu, 2),
        "it_per_s": metrics["it_per_s"],
        "n_gaussians": metrics["n_gaussians"],
        "psnr": metrics["psnr"],
        "ssim": metrics["ssim"],
        "resolution": metrics["resolution"],
        "device": metrics["device"],
        "backend": metrics["backend"],
        "torch_threads": torch.get_num_threads(),
        "deterministic": runtime.deterministic,
        "load_avg_1min": [round(load_before, 2), round(os.getloadavg()[0], 2)],
    }
    json.dump(result, sys.stdout)
    sys.stdout.write("\n")


if __name__ == "__main__":
    main()
