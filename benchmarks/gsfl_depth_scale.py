"""The geometric factor of GSFL's consistency score on trained geometries, for both depth terms. Prints JSON.

For each run folder (a complete geometry stage), renders the expected depth D at `--views` training views spread
along the trajectory and measures, over the pixels GSFL would score (Ω: the ground-truth object pixels where the
scene has them, as in the synthetic demo; else every pixel the Gaussians cover, alpha > 0.5):

- |∇D| (scene units per pixel, the paper's `absolute` term) and |∇D|/D (the `relative` term): median, 90th and
  99th percentiles, and the median depth;
- a typical depth edge: the 99th percentile over Ω (about the pixels beside object boundaries);
- λ_rel = λ_abs · p99(|∇D|) / p99(|∇D|/D) on each run: the λ for which the relative term gives that run's typical
  edge the factor the paper's λ_abs = 0.1 gives it;
- with `--relative-lambda`, the factor's distribution for both terms (shares below 0.99 / 0.9 / 0.5) and a figure.

    PYTHONPATH=src python benchmarks/gsfl_depth_scale.py RUN [RUN ...] [--names demo bird fern] [--views 8]
        [--relative-lambda L] [--figure docs/gsfl_geometric_factor.png] [--threads 1]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from sadgs.gaussians.ply import load_ply
from sadgs.render import camera_tensors, rasterize
from sadgs.run_folder import RunFolder
from sadgs.scene import load_scene
from sadgs.semantic.gates import depth_edge
from sadgs.semantic.truth import GroundTruth

PAPER_LAMBDA = 0.1


def scored_pixels(run_dir: Path, views: int) -> tuple[dict[str, np.ndarray], str]:
    """Per-pixel |∇D|, |∇D|/D and D over Ω at `views` training views, and how Ω was chosen."""
    run = RunFolder(run_dir)
    cfg = run.load_config()
    scene = load_scene(run.data_path(), cfg.data)
    cameras = scene.train_cameras
    picked = [cameras[i] for i in np.linspace(0, len(cameras) - 1, num=min(views, len(cameras))).round().astype(int)]
    truth = GroundTruth.find(run.data_path(), picked)
    g = load_ply(run.root / "geometry" / "point_cloud.ply")
    values = {"absolute": [], "relative": [], "depth": []}
    with torch.no_grad():
        for camera in picked:
            viewmat, K = camera_tensors([camera], "cpu")
            out = rasterize(g.means, g.quats, g.scales, g.opacities, torch.ones(len(g), 1), viewmat, K,
                            camera.width, camera.height, backend="cpu")
            depth = torch.nan_to_num(out.depth[0, ..., 0], nan=0.0, posinf=0.0, neginf=0.0)
            alpha = out.alpha[0, ..., 0]
            omega = torch.from_numpy(truth.ids[camera.name] > 0) if truth else alpha > 0.5
            omega &= depth > 0
            for term in ("absolute", "relative"):
                values[term].append(depth_edge(depth, term)[omega].numpy())
            values["depth"].append(depth[omega].numpy())
    return {k: np.concatenate(v) for k, v in values.items()}, "ground-truth objects" if truth else "alpha > 0.5"


def describe(values: dict[str, np.ndarray], relative_lambda: float | None) -> dict:
    stats = {"pixels": int(values["depth"].size), "median_depth": float(np.median(values["depth"]))}
    for term in ("absolute", "relative"):
        x = values[term]
        stats[term] = {f"p{q}": float(np.percentile(x, q)) for q in (50, 90, 99)}
    stats["typical_edge_factor_paper"] = float(np.exp(-PAPER_LAMBDA * stats["absolute"]["p99"]))
    stats["relative_lambda_matching_paper"] = PAPER_LAMBDA * stats["absolute"]["p99"] / max(stats["relative"]["p99"], 1e-12)
    if relative_lambda is not None:
        for term, lam in (("absolute", PAPER_LAMBDA), ("relative", relative_lambda)):
            factor = np.exp(-lam * values[term])
            stats[term]["lambda"] = lam
            stats[term]["factor_p1"] = float(np.percentile(factor, 1))
            stats[term].update({f"share_factor_below_{t}": float((factor < t).mean()) for t in (0.99, 0.9, 0.5)})
    return stats


def plot(path: Path, scenes: dict[str, dict[str, np.ndarray]], relative_lambda: float) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(scenes), figsize=(6.5 * len(scenes), 5.2), squeeze=False)
    bins = np.linspace(0.0, 1.0, 51)
    for ax, (name, values) in zip(axes[0], scenes.items()):
        for term, lam, colour in (("absolute", PAPER_LAMBDA, "#1f77b4"), ("relative", relative_lambda, "#d62728")):
            factor = np.exp(-lam * values[term])
            label = f"{'|∇D|' if term == 'absolute' else '|∇D|/D'}, λ = {lam:g}: {100 * (factor < 0.9).mean():.1f}% below 0.9"
            ax.hist(factor, bins=bins, weights=np.full(factor.size, 100.0 / factor.size), histtype="step", linewidth=2.2,
                    color=colour, label=label)
        ax.set_yscale("log")
        ax.set_xlabel("geometric factor exp(−λ·edge)", fontsize=13)
        ax.set_ylabel("% of scored pixels", fontsize=13)
        ax.set_title(name, fontsize=14)
        ax.legend(fontsize=11, loc="upper left")
        ax.grid(alpha=0.3)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path)
    parser.add_argument("--names", nargs="*", default=None)
    parser.add_argument("--views", type=int, default=8)
    parser.add_argument("--relative-lambda", type=float, default=None)
    parser.add_argument("--figure", type=Path, default=None)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    names = args.names or [r.name for r in args.runs]
    scenes = {}
    for name, run in zip(names, args.runs):
        values, omega = scored_pixels(run, args.views)
        scenes[name] = values
        print(json.dumps({"scene": name, "run": str(run), "omega": omega, "views": args.views,
                          **describe(values, args.relative_lambda)}), flush=True)
    if args.figure is not None and args.relative_lambda is not None:
        plot(args.figure, scenes, args.relative_lambda)


if __name__ == "__main__":
    main()
