"""Wall time of a 3-scene synthetic `sadgs batch`: one after another in one process vs `--ray local`.

Three `sadgs synth` scenes (seeds 0, 1, 2 of a spec, by default the shipped tabletop) go through the installed
`sadgs batch` command with the demo preset at the given iterations, once per mode, each into a fresh folder:
- `sequential-tN`: without --ray, the scenes one after another with `--runtime.threads N` (the manifest's
  runtime section);
- `ray-PxT`: `--ray local --max-parallel P --cpus-per-scene T` (P scenes at once, T torch threads each).
Prints one JSON object: per mode the wall time, the load average before and after (the machine may be shared),
the per-scene mIoU and PSNR (equal across modes with the same threads: the demo preset is deterministic) and
the summary's mean.

    .venv/bin/python benchmarks/batch.py --out /tmp/bench_batch --modes sequential-t2 ray-2x1 sequential-t1
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import yaml

SADGS = str(Path(sys.executable).parent / "sadgs")


def make_scenes(out: Path, spec: Path | None, count: int) -> list[Path]:
    from sadgs.synthetic import generate_scene, load_spec

    scenes = []
    for seed in range(count):
        folder = out / "scenes" / f"seed_{seed}"
        if not (folder / "synth.json").is_file():
            generate_scene(load_spec(spec), seed, folder, spec_path=spec, overwrite=True, progress=False)
        scenes.append(folder)
    return scenes


def write_manifest(path: Path, scenes: list[Path], threads: int, geometry: int, semantic: int) -> Path:
    path.write_text(yaml.safe_dump({
        "defaults": {"preset": "demo", "runtime": {"threads": threads}, "geometry": {"iterations": geometry},
                     "semantic": {"iterations": semantic}},
        "scenes": [{"name": s.name, "data": str(s)} for s in scenes]}))
    return path


def run_mode(mode: str, out: Path, scenes: list[Path], geometry: int, semantic: int) -> dict:
    sequential, parallel = re.fullmatch(r"sequential-t(\d+)", mode), re.fullmatch(r"ray-(\d+)x(\d+)", mode)
    if not (sequential or parallel):
        raise SystemExit(f"mode {mode!r}: expected sequential-tN or ray-PxT")
    threads = int(sequential.group(1)) if sequential else int(parallel.group(2))
    manifest = write_manifest(out / f"{mode}.yaml", scenes, threads, geometry, semantic)
    command = [SADGS, "batch", str(manifest), "--out", str(out / mode), "--no-progress"]
    if parallel:
        command += ["--ray", "local", "--max-parallel", parallel.group(1), "--cpus-per-scene", parallel.group(2)]
    load_before = os.getloadavg()
    started = time.perf_counter()
    done = subprocess.run(command, capture_output=True, text=True)
    seconds = time.perf_counter() - started
    if done.returncode != 0:
        raise SystemExit(f"{' '.join(command)} failed:\n{done.stderr[-2000:]}")
    summary = json.loads((out / mode / "summary.json").read_text())
    return {"mode": mode, "command": " ".join(command), "wall_s": round(seconds, 1),
            "load_average_before": [round(x, 2) for x in load_before],
            "load_average_after": [round(x, 2) for x in os.getloadavg()],
            "scenes": {n: {k: s[k] for k in ("miou", "psnr", "seconds")} for n, s in summary["scenes"].items()},
            "mean": summary["mean"]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--spec", type=Path, default=None, help="synthetic spec (default: the shipped tabletop)")
    parser.add_argument("--scenes", type=int, default=3)
    parser.add_argument("--geometry-iterations", type=int, default=200)
    parser.add_argument("--semantic-iterations", type=int, default=150)
    parser.add_argument("--modes", nargs="+", default=["sequential-t2", "ray-2x1"])
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    scenes = make_scenes(args.out, args.spec, args.scenes)
    results = [run_mode(mode, args.out, scenes, args.geometry_iterations, args.semantic_iterations) for mode in args.modes]
    print(json.dumps({"benchmark": "sadgs batch wall time", "cpus": os.cpu_count(), "scenes": args.scenes,
                      "spec": str(args.spec) if args.spec else "default tabletop (160x120, 60 views)",
                      "geometry_iterations": args.geometry_iterations, "semantic_iterations": args.semantic_iterations,
                      "modes": results}, indent=2))


if __name__ == "__main__":
    main()
