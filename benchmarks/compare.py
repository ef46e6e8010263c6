"""Speed guard: the working tree against a git revision, in one invocation, sides alternating.

    python benchmarks/compare.py REV                      # e.g. the last landed commit: origin/main, HEAD~3
    python benchmarks/compare.py REV --quick              # only 256²/50k/17 and a 200-iteration geometry run

REV's `src/` is exported (`git archive`) into a temporary folder; each side runs with its own `src` on
PYTHONPATH, so its native CPU kernel builds into its own cache folder (the folder is keyed by the kernel's
source). Every case runs in a fresh process per side, the sides alternating within each repeat (REV, tree,
REV, tree, ...), so a machine that gets busier halfway slows both alike. The cases are the working tree's
`benchmarks/rasterize.py` cpu cases (forward and backward, 17 channels; the 256²/50k case also with
`--deterministic` and on the torch reference) and `benchmarks/geometry.py` on the embedded demo scene (demo
preset). Prints one JSON object per case (medians over the repeats, `ratio` = tree / REV: above 1 is slower)
and then a table; exits 1 when a ratio exceeds `--tolerance`.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
STANDARD = [(size, n) for size in (128, 256, 512) for n in (10_000, 50_000, 200_000)]
"""benchmarks/rasterize.py's nine cpu cases (width = height, Gaussians)."""


def export_source(rev: str, into: Path) -> Path:
    """REV's `src/` under `into`; an unknown revision is a one-line error."""
    if subprocess.run(["git", "rev-parse", "--verify", "--quiet", f"{rev}^{{commit}}"], cwd=REPO,
                      capture_output=True).returncode:
        raise SystemExit(f"compare: {rev!r} is not a commit of {REPO} (give a commit, tag or branch)")
    archive = subprocess.run(["git", "archive", "--format=tar", rev, "src"], cwd=REPO, capture_output=True, check=True)
    subprocess.run(["tar", "-x", "-C", str(into)], input=archive.stdout, check=True)
    return into / "src"


def run_json(command: list[str], src: Path) -> dict:
    """Run a benchmark script with `src` first on PYTHONPATH; its last stdout line is its JSON result."""
    env = {**os.environ, "PYTHONPATH": f"{src}{os.pathsep}{os.environ.get('PYTHONPATH', '')}".rstrip(os.pathsep)}
    done = subprocess.run([sys.executable, *command], capture_output=True, text=True, env=env)
    if done.returncode != 0:
        raise SystemExit(f"compare: {' '.join(command)} failed with {src}: {done.stderr.strip().splitlines()[-1:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def build_kernel(src: Path) -> None:
    probe = "from sadgs.render import cpu_backend; import sys; sys.exit(0 if cpu_backend.available() else 1)"
    env = {**os.environ, "PYTHONPATH": str(src)}
    if subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True).returncode:
        raise SystemExit(f"compare: the native CPU kernel of {src} does not build")


def cases(quick: bool, geometry_iterations: int, scene: Path) -> list[tuple[str, list[str], tuple[str, ...]]]:
    """(name, benchmark command, the timed keys) of every case."""
    raster = str(REPO / "benchmarks" / "rasterize.py")
    chosen = [(256, 50_000)] if quick else STANDARD
    out = []
    for size, n in chosen:
        base = [raster, "--backend", "cpu", "--width", str(size), "--height", str(size), "--gaussians", str(n)]
        out.append((f"cpu {size}²/{n // 1000}k", base, ("ms_forward", "ms_backward")))
        if (size, n) == (256, 50_000):
            out.append((f"cpu {size}²/{n // 1000}k deterministic", [*base, "--deterministic"], ("ms_forward", "ms_backward")))
            torch_case = [raster, "--backend", "torch", "--width", str(size), "--height", str(size), "--gaussians", str(n)]
            out.append((f"torch {size}²/{n // 1000}k", torch_case, ("ms_forward", "ms_backward")))
    out.append((f"geometry demo {geometry_iterations} it",
                [str(REPO / "benchmarks" / "geometry.py"), "--data", str(scene), "--preset", "demo",
                 "--iterations", str(geometry_iterations)], ("train_s", "wall_s")))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("rev", help="the git revision to compare the working tree against")
    parser.add_argument("--repeats", type=int, default=3, help="runs per case and side (medians)")
    parser.add_argument("--quick", action="store_true", help="only the 256²/50k cases and the geometry run")
    parser.add_argument("--geometry-iterations", type=int, default=200)
    parser.add_argument("--tolerance", type=float, default=1.10, help="a ratio above this fails the comparison")
    args = parser.parse_args()
    if args.repeats < 1:
        raise SystemExit("compare: --repeats must be at least 1")

    with tempfile.TemporaryDirectory(prefix="sadgs-compare-") as tmp:
        tmp = Path(tmp)
        sides = {args.rev: export_source(args.rev, tmp), "tree": REPO / "src"}
        for src in sides.values():
            build_kernel(src)
        scene = tmp / "demo_scene"
        subprocess.run([sys.executable, "-m", "sadgs", "synth", "--out", str(scene), "--no-progress"], check=True,
                       env={**os.environ, "PYTHONPATH": str(REPO / "src")}, capture_output=True)
        rows = []
        for name, command, keys in cases(args.quick, args.geometry_iterations, scene):
            samples: dict[str, list[dict]] = {side: [] for side in sides}
            for _ in range(args.repeats):
                for side, src in sides.items():
                    samples[side].append(run_json(command, src))
            for key in keys:
                rev_value = statistics.median(s[key] for s in samples[args.rev])
                tree_value = statistics.median(s[key] for s in samples["tree"])
                row = {"case": name, "metric": key, "rev": args.rev, "rev_value": round(rev_value, 2),
                       "tree_value": round(tree_value, 2), "ratio": round(tree_value / rev_value, 3),
                       "repeats": args.repeats, "load_avg_1min": round(os.getloadavg()[0], 2)}
                if key == "train_s":
                    row.update(rev_psnr=samples[args.rev][0]["psnr"], tree_psnr=samples["tree"][0]["psnr"],
                               rev_gaussians=samples[args.rev][0]["n_gaussians"],
                               tree_gaussians=samples["tree"][0]["n_gaussians"])
                print(json.dumps(row), flush=True)
                rows.append(row)
    print(f"\n| case | metric | {args.rev} | tree | tree / {args.rev} |\n|---|---|---|---|---|")
    for row in rows:
        flag = " (slower)" if row["ratio"] > args.tolerance else ""
        print(f"| {row['case']} | {row['metric']} | {row['rev_value']} | {row['tree_value']} | {row['ratio']:.2f}{flag} |")
    raise SystemExit(1 if any(row["ratio"] > args.tolerance for row in rows) else 0)


if __name__ == "__main__":
    main()
