"""Where the native CPU rasterizer's time goes, and what share of the core's peak FLOP/s it reaches. Prints JSON.

The standard case of `benchmarks/rasterize.py` (default 256²/50k/17 channels, ~50 Gaussians per pixel) runs
phase by phase through the extension's own entry points on ONE thread, each phase timed alone (best of
`--repeats`, wall and process CPU time): projection, binning and depth sort, the composite forward, the
composite backward and the projection backward.

FLOPs are counted from the kernel's source (`render/csrc/rasterize_cpu.cpp`), per evaluated SIMD lane (a
pixel of an 8-wide chunk the forward tested against a Gaussian, `work` × 8), multiply, add and FMA each
counted as its flops (an FMA is 2), compares and selects as none:
- forward, per lane: dx 2, the falloff 9, exp 22 (range reduction 7, degree-6 polynomial 14, scale 1),
  o·exp 1, the new T 2, the weight 1 = 38; per channel, one FMA into the sum = 2 per lane;
- backward, per lane: the forward's alpha again with 1/(1 − α) and T in front = 38, the gradient of α and of
  the conic, mean and opacity = 34; per channel, two FMAs (dL/dout · v and the value's gradient) = 4.
The backward walks the same chunks up to each pixel's last blended Gaussian, so the forward's lane count is
an upper bound of its work (its share below is then an upper bound too).

The peak is measured (a float32 matrix product on one thread, torch's BLAS, as near the FMA units' limit as
this machine gets) and also given from the core's clock and vector width (AVX2 + FMA: 2 FMA units × 8 lanes
× 2 flops per cycle).

    PYTHONPATH=src python benchmarks/kernel_profile.py [--width 256 --height 256 --gaussians 50000 --channels 17]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from rasterize import benchmark_scene  # noqa: E402  (the standard scene, one definition)

FORWARD_LANE_FLOPS = 38
FORWARD_CHANNEL_FLOPS = 2
BACKWARD_LANE_FLOPS = 38 + 34
BACKWARD_CHANNEL_FLOPS = 4
LANES_PER_CHUNK = 8


def best(fn, repeats: int) -> tuple[float, float, object]:
    """Best wall and process-CPU milliseconds of `repeats` calls, and the last call's result."""
    walls, cpus, result = [], [], None
    for _ in range(repeats):
        start, cpu = time.perf_counter(), time.process_time()
        result = fn()
        walls.append(1e3 * (time.perf_counter() - start))
        cpus.append(1e3 * (time.process_time() - cpu))
    return min(walls), min(cpus), result


def measured_peak_gflops(repeats: int) -> float:
    a, b = torch.randn(2048, 2048), torch.randn(2048, 2048)
    wall, _, _ = best(lambda: a @ b, repeats)
    return 2 * 2048**3 / (wall / 1e3) / 1e9


def clock_peak_gflops() -> float | None:
    """Peak of one core from /proc/cpuinfo: MHz × flops per cycle for its widest FMA (AVX2: 32, AVX-512: 64)."""
    try:
        info = Path("/proc/cpuinfo").read_text()
    except OSError:
        return None
    flags = next((line for line in info.splitlines() if line.startswith("flags")), "")
    mhz = next((float(line.split(":")[1]) for line in info.splitlines() if line.startswith("cpu MHz")), None)
    if mhz is None or " fma" not in flags:
        return None
    per_cycle = 64 if " avx512f" in flags else 32 if " avx2" in flags else 16
    return mhz * 1e6 * per_cycle / 1e9


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--width", type=int, default=256)
    parser.add_argument("--height", type=int, default=256)
    parser.add_argument("--gaussians", type=int, default=50_000)
    parser.add_argument("--channels", type=int, default=17)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    torch.set_num_threads(1)

    from sadgs.render import cpu_backend
    from sadgs.render.projection import LOWPASS_EPS2D

    if not cpu_backend.available():
        raise SystemExit("the native CPU extension is not built here (see `sadgs doctor`)")
    ext = cpu_backend._extension()
    s = benchmark_scene(args.width, args.height, args.gaussians, args.channels)
    W, H = s["width"], s["height"]
    inputs = [t.contiguous() for t in (s["means"], s["quats"], s["scales"], s["opacities"], s["viewmats"], s["Ks"])]
    phases: dict[str, dict[str, float]] = {}

    def record(name: str, fn):
        wall, cpu, result = best(fn, args.repeats)
        phases[name] = {"ms": round(wall, 2), "cpu_ms": round(cpu, 2)}
        return result

    means2d, conics, depths, radii, valid = record(
        "project_forward", lambda: ext.project_forward(*inputs, W, H, 0.01, 1e10, LOWPASS_EPS2D))
    opacities = s["opacities"][None].contiguous()
    values = torch.cat([s["values"][None], depths[..., None]], dim=-1).contiguous()
    offsets, ids = record("bin_and_sort", lambda: ext.bin_gaussians(means2d, radii.contiguous(), depths.contiguous(), W, H))
    rendered, transmittance, last, blended, boxes, work = record(
        "composite_forward", lambda: ext.composite_forward(means2d, conics, opacities, values, offsets, ids, W, H))
    grad_leading = torch.randn(1, H, W, values.shape[-1] - 1)
    grad_last, grad_alpha = torch.randn(1, H, W, 1), torch.randn(1, H, W)
    g_means2d, g_conics, g_opac, _ = record("composite_backward", lambda: ext.composite_backward(
        means2d, conics, opacities, values, offsets, ids, boxes, work, transmittance, last,
        grad_leading, grad_last, grad_alpha, W, H, False))
    record("project_backward", lambda: ext.project_backward(
        *inputs[:3], *inputs[4:], valid, g_means2d, g_conics, torch.zeros_like(depths), W, H, 0.01, 1e10, LOWPASS_EPS2D))

    lanes = int(work.sum()) * LANES_PER_CHUNK
    channels = values.shape[-1]
    forward_flops = lanes * (FORWARD_LANE_FLOPS + FORWARD_CHANNEL_FLOPS * channels)
    backward_flops = lanes * (BACKWARD_LANE_FLOPS + BACKWARD_CHANNEL_FLOPS * channels)
    peak = measured_peak_gflops(args.repeats)
    clock = clock_peak_gflops()

    def share(flops: float, phase: str) -> dict[str, float | None]:
        gflops = flops / (phases[phase]["cpu_ms"] / 1e3) / 1e9
        return {"gflops": round(gflops, 2), "share_of_measured_peak": round(gflops / peak, 4),
                "share_of_clock_peak": None if clock is None else round(gflops / clock, 4)}

    total = sum(p["ms"] for p in phases.values())
    print(json.dumps({
        "width": W, "height": H, "n_gaussians": args.gaussians, "channels": channels, "threads": 1,
        "load_1min": round(os.getloadavg()[0], 2),
        "phases": {k: {**v, "share_of_time": round(v["ms"] / total, 3)} for k, v in phases.items()},
        "evaluated_lanes": lanes, "blended_pairs": int(blended), "blended_share_of_lanes": round(int(blended) / lanes, 3),
        "pairs_per_s_composite_forward": round(int(blended) / (phases["composite_forward"]["ms"] / 1e3)),
        "peak_gflops_measured_matmul": round(peak, 1), "peak_gflops_clock": None if clock is None else round(clock, 1),
        "forward": share(forward_flops, "composite_forward"),
        "backward_upper_bound": share(backward_flops, "composite_backward"),
    }, indent=1))


if __name__ == "__main__":
    main()
