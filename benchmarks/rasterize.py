"""Rasterizer benchmark: one JSON object per case on stdout.

    PYTHONPATH=src python benchmarks/rasterize.py                       # the 9 standard cases, cpu and torch
    PYTHONPATH=src python benchmarks/rasterize.py --backend cpu --width 256 --height 256 --gaussians 50000

`channels` counts the rendered channels including depth (17 = 16 features + depth, as the semantic stage
renders). The scene is built so that about 50 Gaussians overlap each pixel (summed footprint area of the
alpha ≥ 1/255 ellipses = 50 × W × H) with opacities low enough that blending rarely stops early, so `pairs`
(pixel–Gaussian pairs blended in the forward) ≈ 50 × W × H. Every case runs in a fresh process so that
`peak_rss_mb` (the process's peak resident memory) belongs to that case alone. The `torch` reference is only
run on the cases where it fits in memory and time (W·H·N ≤ 256²·50k) unless `--torch-all` is given.
"""

from __future__ import annotations

import argparse
import json
import math
import resource
import subprocess
import sys
import time
from pathlib import Path

import torch

SIZES = (128, 256, 512)
COUNTS = (10_000, 50_000, 200_000)
TARGET_OVERLAP = 50.0
TORCH_LIMIT = 256 * 256 * 50_000


def camera(width: int, height: int) -> tuple[torch.Tensor, torch.Tensor]:
    """A camera at the origin looking down +z with a 60° horizontal field of view."""
    focal = 0.5 * width / math.tan(math.radians(30))
    K = torch.tensor([[focal, 0.0, width / 2], [0.0, focal, height / 2], [0.0, 0.0, 1.0]])
    return torch.eye(4)[None], K[None]


def footprint_overlap(means, quats, scales, opacities, viewmats, Ks, width, height) -> float:
    """Mean number of Gaussians whose alpha ≥ 1/255 ellipse covers a pixel (ellipse areas / image area)."""
    from sadgs.render.projection import ALPHA_THRESHOLD, project

    proj = project(means, quats, scales, opacities, viewmats, Ks, width, height)
    valid = (proj.radii > 0).all(-1)
    a, b, c = proj.conics.unbind(-1)
    det_conic = (a * c - b * b).clamp_min(1e-30)
    extend_sq = 2.0 * torch.log((opacities[None] / ALPHA_THRESHOLD).clamp_min(1.0))
    area = math.pi * extend_sq / torch.sqrt(det_conic)
    return float(area[valid].sum()) / (width * height)


def benchmark_scene(width: int, height: int, n: int, channels: int, seed: int = 0) -> dict:
    """Gaussians spread through the view frustum (depth 2–6) with ~50 overlapping each pixel."""
    gen = torch.Generator().manual_seed(seed)
    viewmats, Ks = camera(width, height)
    depth = 2.0 + 4.0 * torch.rand(n, generator=gen)
    half_w = 1.1 * depth * (width / 2) / Ks[0, 0, 0]
    half_h = 1.1 * depth * (height / 2) / Ks[0, 1, 1]
    means = torch.stack(
        [(2 * torch.rand(n, generator=gen) - 1) * half_w, (2 * torch.rand(n, generator=gen) - 1) * half_h, depth], dim=-1
    )
    quats = torch.randn(n, 4, generator=gen)
    shape = 0.5 + torch.rand(n, 3, generator=gen)
    opacities = 0.05 + 0.3 * torch.rand(n, generator=gen)
    base = 0.01
    for _ in range(3):  # overlap grows like scale²; the 0.3 px blur makes it converge in a few steps
        overlap = footprint_overlap(means, quats, base * shape, opacities, viewmats, Ks, width, height)
        base *= math.sqrt(TARGET_OVERLAP / max(overlap, 1e-6))
    values = torch.rand(n, max(channels - 1, 0), generator=gen)
    return {
        "means": means, "quats": quats, "scales": base * shape, "opacities": opacities, "values": values,
        "viewmats": viewmats, "Ks": Ks, "width": width, "height": height,
    }


def blended_pairs(scene: dict) -> int | None:
    from sadgs.render import cpu_backend
    from sadgs.render.projection import project

    if not cpu_backend.available():
        return None
    s = scene
    proj = project(s["means"], s["quats"], s["scales"], s["opacities"], s["viewmats"], s["Ks"], s["width"], s["height"])
    return cpu_backend.blended_pairs(proj.means2d, proj.conics, s["opacities"][None], proj.radii, proj.depths, s["width"], s["height"])


def time_case(scene: dict, backend: str, repeats: int) -> tuple[float, float, float, float]:
    """Best forward and backward wall times and process CPU times (ms) over `repeats` runs."""
    from sadgs.render import rasterize

    params = {k: scene[k].clone().requires_grad_(True) for k in ("means", "quats", "scales", "opacities", "values")}
    forward, backward, cpu_forward, cpu_backward = [], [], [], []
    for _ in range(repeats):
        for p in params.values():
            p.grad = None
        start, cpu_start = time.perf_counter(), time.process_time()
        out = rasterize(
            params["means"], params["quats"], params["scales"], params["opacities"], params["values"],
            scene["viewmats"], scene["Ks"], scene["width"], scene["height"], backend=backend,
        )
        middle, cpu_middle = time.perf_counter(), time.process_time()
        loss = out.colors.square().sum() + out.depth.sum() + out.alpha.sum()
        loss.backward()
        end, cpu_end = time.perf_counter(), time.process_time()
        if out.meta["backend"] != backend:
            raise SystemExit(f"backend {backend!r} is not available here (ran {out.meta['backend']!r})")
        forward.append(1000 * (middle - start))
        backward.append(1000 * (end - middle))
        cpu_forward.append(1000 * (cpu_middle - cpu_start))
        cpu_backward.append(1000 * (cpu_end - cpu_middle))
    return min(forward), min(backward), min(cpu_forward), min(cpu_backward)


def run_case(backend: str, width: int, height: int, n: int, channels: int, repeats: int) -> dict:
    from sadgs.render import deterministic

    if backend == "cpu":  # build / load the extension and warm the caches outside the timed runs
        small = benchmark_scene(32, 32, 200, channels)
        time_case(small, "cpu", 1)
    scene = benchmark_scene(width, height, n, channels)
    ms_forward, ms_backward, cpu_ms_forward, cpu_ms_backward = time_case(scene, backend, repeats)
    pairs = blended_pairs(scene)
    return {
        "backend": backend, "width": width, "height": height, "n_gaussians": n, "channels": channels,
        "ms_forward": round(ms_forward, 2), "ms_backward": round(ms_backward, 2), "pairs": pairs,
        "cpu_ms_forward": round(cpu_ms_forward, 2), "cpu_ms_backward": round(cpu_ms_backward, 2),
        "pairs_per_s_forward": None if pairs is None else round(pairs / (ms_forward / 1000)),
        "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
        "threads": torch.get_num_threads(), "deterministic": deterministic(),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--backend", choices=("cpu", "torch"))
    parser.add_argument("--width", type=int)
    parser.add_argument("--height", type=int)
    parser.add_argument("--gaussians", type=int)
    parser.add_argument("--channels", type=int, default=17)
    parser.add_argument("--repeats", type=int, default=0, help="timed runs per case, best kept (default: 5 for cpu, 2 for torch: torch's first run pays its allocator warm-up, 30-50%% of a run)")
    parser.add_argument("--threads", type=int, default=0, help="torch / OpenMP threads (default: torch's default)")
    parser.add_argument("--torch-all", action="store_true", help="also run torch on the cases beyond 256²/50k")
    parser.add_argument("--deterministic", action="store_true", help="sadgs.render.set_deterministic(True): fixed-order gradient sums")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.deterministic:
        from sadgs.render import set_deterministic

        set_deterministic(True)
    single = [args.backend, args.width, args.height, args.gaussians]
    if any(v is not None for v in single):
        backend = args.backend or "cpu"
        width = args.width or 256
        height = args.height or width
        n = args.gaussians or 50_000
        repeats = args.repeats or (5 if backend == "cpu" else 2)
        print(json.dumps(run_case(backend, width, height, n, args.channels, repeats)), flush=True)
        return
    for size in SIZES:
        for n in COUNTS:
            for backend in ("cpu", "torch"):
                if backend == "torch" and size * size * n > TORCH_LIMIT and not args.torch_all:
                    continue
                command = [sys.executable, str(Path(__file__).resolve()), "--backend", backend, "--width", str(size),
                           "--height", str(size), "--gaussians", str(n), "--channels", str(args.channels)]
                if args.repeats:
                    command += ["--repeats", str(args.repeats)]
                if args.threads:
                    command += ["--threads", str(args.threads)]
                if args.deterministic:
                    command.append("--deterministic")
                done = subprocess.run(command, capture_output=True, text=True)
                if done.returncode != 0:
                    print(json.dumps({"backend": backend, "width": size, "height": size, "n_gaussians": n,
                                      "error": done.stderr.strip().splitlines()[-1:]}), flush=True)
                else:
                    print(done.stdout.strip(), flush=True)


if __name__ == "__main__":
    main()
