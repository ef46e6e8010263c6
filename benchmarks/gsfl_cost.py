"""What GSFL adds to a semantic iteration on CPU. Prints JSON.

Trains the same run's semantic field twice for the same number of iterations, once SAD-only (GSFL off)
and once with GSFL active from the first iteration (warm-up 0, so every iteration pays for the
consistency score, the gates and the EMA accumulation), and reports ms per iteration of the training
loop (excluding set-up and outputs) and the ratio. Each run works on a copy of the run folder, so the
original is left as it was. Goal: ratio ≤ 1.30.

    PYTHONPATH=src python benchmarks/gsfl_cost.py RUN [--iterations 200] [--backend cpu] [--preset demo]

RUN needs complete geometry and priors stages (e.g. the demo scene after `sadgs geometry --preset demo`).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import tempfile
import warnings
from pathlib import Path

import torch

from sadgs.config import preset
from sadgs.semantic.stage import run_semantic


def timed_run(run_dir: Path, semantic) -> float:
    with tempfile.TemporaryDirectory() as tmp:
        copy = Path(tmp) / "run"
        shutil.copytree(run_dir, copy, ignore=shutil.ignore_patterns("semantic", "eval", "query"))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            metrics = run_semantic(copy, semantic, progress=False)
    return float(metrics["ms_per_iteration"])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path)
    parser.add_argument("--iterations", type=int, default=200)
    parser.add_argument("--backend", default="cpu")
    parser.add_argument("--preset", default="demo")
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0 = leave torch's default)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    base = dataclasses.replace(
        preset(args.preset).semantic, iterations=args.iterations, checkpoint_every=0, backend=args.backend
    )
    off = dataclasses.replace(base, gsfl=dataclasses.replace(base.gsfl, enabled=False))
    on = dataclasses.replace(base, gsfl=dataclasses.replace(base.gsfl, enabled=True, warmup_fraction=0.0))
    timed_run(args.run, dataclasses.replace(off, iterations=min(20, args.iterations)))  # warm caches and JIT
    ms_off = timed_run(args.run, off)
    ms_on = timed_run(args.run, on)
    print(
        json.dumps(
            {
                "run": str(args.run),
                "iterations": args.iterations,
                "backend": args.backend,
                "torch_threads": torch.get_num_threads(),
                "ms_per_iteration_gsfl_off": round(ms_off, 3),
                "ms_per_iteration_gsfl_on": round(ms_on, 3),
                "ratio": round(ms_on / ms_off, 4),
                "goal_ratio": 1.30,
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
