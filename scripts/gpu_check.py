"""Check the gsplat backend against the torch and cpu backends, then print a speed table.

Run on a machine with a CUDA GPU and gsplat installed (see scripts/gpu_check.sh). Every scene is rendered by
gsplat on CUDA and by `torch` and `cpu` on CPU copies of the same tensors; values and the gradients of every
input (and of meta["means2d"]) are compared. `--candidate cpu` runs the same comparison with the cpu backend
in place of gsplat, to check this script on a machine without a GPU.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))
sys.path.insert(0, str(ROOT / "benchmarks"))

from rasterize import benchmark_scene  # noqa: E402  (benchmarks/rasterize.py)

from sadgs.render import rasterize  # noqa: E402

TOLERANCE = 1e-3
"""Max |gsplat − torch| over the tensor's largest magnitude. Looser than the cpu/torch 1e-4 because gsplat's
kernels use fast intrinsics (__expf) and a different summation order."""


def hard_scene(n: int, width: int, height: int, n_cameras: int, seed: int) -> dict:
    """Random Gaussians in front of the cameras plus the awkward ones: behind, off screen, huge, degenerate."""
    gen = torch.Generator().manual_seed(seed)
    means = torch.cat([(torch.rand(n, 2, generator=gen) - 0.5) * 2.4, 2 + 3 * torch.rand(n, 1, generator=gen)], 1)
    scales = 0.02 + 0.25 * torch.rand(n, 3, generator=gen)
    opacities = 0.05 + 0.9 * torch.rand(n, generator=gen)
    if n >= 6:
        means[0, 2] = -1.0
        means[1] = torch.tensor([40.0, 0.0, 3.0])
        scales[2] = torch.tensor([30.0, 25.0, 40.0])
        scales[3] = 0.0
        scales[4] = torch.tensor([0.3, 0.0, 1e-8])
        opacities[5] = 0.9999
    viewmats, Ks = [], []
    for i in range(n_cameras):
        angle = 0.1 + 0.07 * i
        v = torch.eye(4)
        v[:3, :3] = torch.tensor([[math.cos(angle), 0, math.sin(angle)], [0, 1, 0], [-math.sin(angle), 0, math.cos(angle)]])
        v[:3, 3] = torch.tensor([0.05, -0.1, 0.2])
        f = 0.9 * max(width, height)
        viewmats.append(v)
        Ks.append(torch.tensor([[f, 0, width / 2 + 0.3], [0, 1.05 * f, height / 2 - 0.2], [0, 0, 1.0]]))
    return {
        "means": means, "quats": torch.randn(n, 4, generator=gen), "scales": scales, "opacities": opacities,
        "viewmats": torch.stack(viewmats), "Ks": torch.stack(Ks), "width": width, "height": height,
    }


def cases() -> list[tuple[str, dict, dict]]:
    gen = torch.Generator().manual_seed(7)
    out = []
    s = hard_scene(400, 64, 48, 2, seed=1)
    out.append(("SH degree 3, 2 cameras, hard cases", s, {"values": 0.5 * torch.randn(400, 16, 3, generator=gen), "sh_degree": 3}))
    s = hard_scene(600, 80, 60, 1, seed=2)
    out.append(("16 features + background", s, {"values": torch.rand(600, 16, generator=gen), "backgrounds": torch.rand(1, 16, generator=gen)}))
    s = hard_scene(300, 50, 37, 1, seed=3)
    out.append(("33 channels, 50x37", s, {"values": torch.rand(300, 33, generator=gen)}))
    s = hard_scene(300, 33, 17, 2, seed=4)
    out.append(("1 channel, per-camera values", s, {"values": torch.rand(2, 300, 1, generator=gen)}))
    return out


def render(backend: str, device: str, scene: dict, extra: dict, seed: int) -> dict:
    """Outputs and gradients (moved to the CPU) of a fixed random linear loss."""
    leaves = {k: scene[k].clone().to(device).requires_grad_(True) for k in ("means", "quats", "scales", "opacities")}
    leaves["values"] = extra["values"].clone().to(device).requires_grad_(True)
    bg = extra.get("backgrounds")
    out = rasterize(
        leaves["means"], leaves["quats"], leaves["scales"], leaves["opacities"], leaves["values"],
        scene["viewmats"].to(device), scene["Ks"].to(device), scene["width"], scene["height"],
        sh_degree=extra.get("sh_degree"), backgrounds=None if bg is None else bg.to(device), backend=backend,
    )
    assert out.meta["backend"] == backend, (backend, out.meta["backend"])
    out.meta["means2d"].retain_grad()
    gen = torch.Generator().manual_seed(seed)
    weights = [torch.randn(t.shape, generator=gen).to(device) for t in (out.colors, out.depth, out.alpha)]
    loss = (out.colors * weights[0]).sum() + 0.1 * (out.depth * weights[1]).sum() + (out.alpha * weights[2]).sum()
    loss.backward()
    result = {"colors": out.colors, "depth": out.depth, "alpha": out.alpha, "means2d.grad": out.meta["means2d"].grad}
    result.update({f"{k}.grad": v.grad for k, v in leaves.items()})
    result = {k: v.detach().float().cpu() for k, v in result.items()}
    result["radii"] = out.meta["radii"].cpu()
    return result


def relative_error(a: torch.Tensor, b: torch.Tensor) -> float:
    scale = float(b.abs().max()) if b.numel() else 0.0
    return float((a - b).abs().max()) / scale if scale > 0 else float((a - b).abs().max()) if a.numel() else 0.0


def check(candidate: str) -> bool:
    device = "cuda" if candidate == "gsplat" else "cpu"
    ok = True
    print(f"\n== agreement: {candidate} ({device}) vs torch and cpu (CPU), max |diff| / max |reference|, pass ≤ {TOLERANCE:g}")
    for name, scene, extra in cases():
        got = render(candidate, device, scene, extra, seed=11)
        for reference in ("torch", "cpu"):
            ref = render(reference, "cpu", scene, extra, seed=11)
            radii_same = float((got["radii"] == ref["radii"]).all(-1).float().mean())
            errors = {k: relative_error(got[k], ref[k]) for k in ref if k != "radii"}
            worst = max(errors, key=errors.get)
            passed = errors[worst] <= TOLERANCE and radii_same >= 0.99
            ok &= passed
            detail = " ".join(f"{k}={v:.1e}" for k, v in errors.items())
            print(f"[{'PASS' if passed else 'FAIL'}] {name} vs {reference}: radii equal {100 * radii_same:.1f}%  {detail}")
    return ok


def timed(backend: str, device: str, scene: dict, repeats: int) -> tuple[float, float]:
    leaves = {k: scene[k].to(device).clone().requires_grad_(True) for k in ("means", "quats", "scales", "opacities", "values")}
    viewmats, Ks = scene["viewmats"].to(device), scene["Ks"].to(device)
    sync = torch.cuda.synchronize if device == "cuda" else (lambda: None)
    best_f = best_b = float("inf")
    for _ in range(repeats):
        sync()
        t0 = time.perf_counter()
        out = rasterize(leaves["means"], leaves["quats"], leaves["scales"], leaves["opacities"], leaves["values"],
                        viewmats, Ks, scene["width"], scene["height"], backend=backend)
        sync()
        t1 = time.perf_counter()
        (out.colors.square().sum() + out.depth.sum() + out.alpha.sum()).backward()
        sync()
        t2 = time.perf_counter()
        best_f, best_b = min(best_f, 1000 * (t1 - t0)), min(best_b, 1000 * (t2 - t1))
    return best_f, best_b


def speed_table(candidate: str, with_torch_at: int) -> None:
    device = "cuda" if candidate == "gsplat" else "cpu"
    print(f"\n== speed (17 channels = 16 features + depth, ~50 Gaussians per pixel; best of runs; CPU threads {torch.get_num_threads()})")
    print(f"{'backend':8s} {'device':6s} {'size':>9s} {'gaussians':>9s} {'fwd ms':>9s} {'bwd ms':>9s}")
    for size, n in ((256, 50_000), (512, 200_000)):
        scene = benchmark_scene(size, size, n, 17)
        runs = [(candidate, device, 3)]
        if candidate != "cpu":
            runs.append(("cpu", "cpu", 2))
        if size <= with_torch_at:
            runs.append(("torch", "cpu", 1))
        for backend, dev, repeats in runs:
            if backend == candidate:
                timed(backend, dev, benchmark_scene(32, 32, 200, 17), 1)  # warm up (kernel loading)
            fwd, bwd = timed(backend, dev, scene, repeats)
            print(f"{backend:8s} {dev:6s} {size:>4d}x{size:<4d} {n:>9d} {fwd:9.1f} {bwd:9.1f}", flush=True)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--candidate", choices=("gsplat", "cpu"), default="gsplat")
    parser.add_argument("--torch-up-to", type=int, default=256, help="largest image side timed with the slow torch backend")
    args = parser.parse_args()
    if args.candidate == "gsplat":
        if not torch.cuda.is_available():
            print("gpu_check: no CUDA device visible (use --candidate cpu to check this script on a CPU)")
            return 2
        print(f"device: {torch.cuda.get_device_name()}  torch {torch.__version__}")
        start = time.perf_counter()
        timed("gsplat", "cuda", benchmark_scene(32, 32, 200, 17), 1)
        print(f"gsplat first call (JIT compile if not prebuilt): {time.perf_counter() - start:.1f} s", flush=True)
    ok = check(args.candidate)
    speed_table(args.candidate, args.torch_up_to)
    print("\nALL PASS" if ok else "\nSOME CHECKS FAILED")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
