"""What GSFL adds to a semantic iteration on CPU. Prints JSON.

Trains the same run's semantic field twice for the same number of iterations, once SAD-only (GSFL off)
and once with GSFL active from the first iteration (warm-up 0, so every iteration pays for the
consistency score, the gates and the EMA accumulation), and reports ms per iteration of the training
loop (excluding set-up and outputs) and the ratio. Each run works on a copy of the run folder, so the
original is left as it was. Goal: ratio ≤ 1.30.

    PYTHONPATH=src python benchmarks/gsfl_cost.py RUN [--iterations 200] [--backend cpu] [--threads N]

RUN needs complete geometry and priors stages (e.g. `sadgs demo --out RUN`, or `sadgs geometry DATA --out RUN
--preset demo` then `sadgs priors`). The semantic settings start from RUN's recorded config; --device,
--backend and --threads replace its runtime section.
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

from sadgs.run_folder import RunFolder
from sadgs.runtime import Runtime, start_runtime
from sadgs.semantic.stage import run_semantic


def timed_run(run_dir: Path, semantic, runtime: Runtime) -> float:
    with tempfile.TemporaryDirectory() as tmp:
        copy = Path(tmp) / "run"
        shutil.copytree(run_dir, copy, ignore=shutil.ignore_patterns("semantic", "eval", "query"))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            metrics = run_semantic(copy, semantic, runtime, progress=False)
    return float(metrics["ms_per_iteration"])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path)
    parser.add_argument("--iterations", type=int, default=200)
    parser.add_argument("--device", default="cpu", help="auto, cpu, cuda or cuda:N")
    parser.add_argument("--backend", default="cpu", choices=["auto", "torch", "cpu", "gsplat"])
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0 = leave torch's default)")
    args = parser.parse_args()
    recorded = RunFolder(args.run).load_config()
    runtime = start_runtime(dataclasses.replace(recorded.runtime, device=args.device, backend=args.backend,
                                                threads=args.threads))
    base = dataclasses.replace(recorded.semantic, iterations=args.iterations, checkpoint_every=0)
    off = dataclasses.replace(base, gsfl=dataclasses.replace(base.gsfl, enabled=False))
    on = dataclasses.replace(base, gsfl=dataclasses.replace(base.gsfl, enabled=True, warmup_fraction=0.0))
    timed_run(args.run, dataclasses.replace(off, iterations=min(20, args.iterations)), runtime)  # warm caches and JIT
    ms_off = timed_run(args.run, off, runtime)
    ms_on = timed_run(args.run, on, runtime)
    print(
        json.dumps(
            {
                "run": str(args.run),
                "iterations": args.iterations,
                "device": str(runtime.device),
                "backend": runtime.backend,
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
