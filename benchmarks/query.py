"""Query decode speed: ms per query and view at 988×731, fast (folded) vs full path. Prints JSON.

Times the decode of an already rendered d-dim feature map into a relevancy map (φ + relevancy), i.e.
rendering is excluded; with `--render N` it also times rendering N random Gaussians' features through
`sadgs.render.rasterize` at the same size, reported separately. Weights are random: speed does not
depend on them. Runs on the CPU and, when present, on CUDA.

    PYTHONPATH=src python benchmarks/query.py [--width 988 --height 731 --repeats 5 --render 200000]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import torch

from sadgs.query.relevancy import FoldedQuery, relevancy_full
from sadgs.semantic.head import ProjectionHead


def _timed(fn, device: torch.device, repeats: int) -> tuple[float, torch.Tensor]:
    out = fn()  # warm-up (allocations, kernels)
    times = []
    for _ in range(repeats):
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        start = time.perf_counter()
        out = fn()
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        times.append((time.perf_counter() - start) * 1000.0)
    return statistics.median(times), out


def _render_ms(device: torch.device, n: int, width: int, height: int, dim: int, repeats: int) -> dict:
    import math

    from sadgs.render import rasterize

    g = torch.Generator().manual_seed(0)
    means = (torch.rand(n, 3, generator=g) - 0.5) * 2.0
    means[:, 2] += 4.0
    quats = torch.nn.functional.normalize(torch.randn(n, 4, generator=g), dim=-1)
    scales = torch.rand(n, 3, generator=g) * 0.02 + 0.005
    opacities = torch.rand(n, generator=g) * 0.8 + 0.1
    values = torch.randn(n, dim, generator=g)
    f = 0.5 * width / math.tan(math.radians(30))
    K = torch.tensor([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1]], dtype=torch.float32)[None]
    tensors = [t.to(device) for t in (means, quats, scales, opacities, values, torch.eye(4)[None], K)]

    def render():
        with torch.no_grad():
            return rasterize(*tensors[:5], tensors[5], tensors[6], width, height).colors

    ms, _ = _timed(render, device, repeats)
    return {"gaussians": n, "render_features_ms": round(ms, 2)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--width", type=int, default=988)
    parser.add_argument("--height", type=int, default=731)
    parser.add_argument("--feature-dim", type=int, default=16)
    parser.add_argument("--hidden-dim", type=int, default=128)
    parser.add_argument("--text-dim", type=int, default=512, help="512 = CLIP ViT-B-16 (the paper), 384 = MiniLM")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--temperature", type=float, default=0.1)
    parser.add_argument("--render", type=int, default=0, help="also time rendering this many Gaussians (0 = skip)")
    parser.add_argument("--devices", default="cpu,cuda", help="comma-separated; cuda is skipped when absent")
    args = parser.parse_args()

    torch.manual_seed(0)
    results = {"width": args.width, "height": args.height, "feature_dim": args.feature_dim,
               "hidden_dim": args.hidden_dim, "text_dim": args.text_dim, "torch": torch.__version__,
               "cpu_threads": torch.get_num_threads(), "devices": {}}
    for name in args.devices.split(","):
        if name == "cuda" and not torch.cuda.is_available():
            continue
        device = torch.device(name)
        head = ProjectionHead(args.feature_dim, args.hidden_dim, args.text_dim).to(device).eval()
        text = torch.nn.functional.normalize(torch.randn(5, args.text_dim, device=device), dim=-1)
        query, canonical = text[0], text[1:]
        features = torch.randn(args.height, args.width, args.feature_dim, device=device)
        folded = FoldedQuery(head, query, canonical, args.temperature)
        fold_ms, _ = _timed(lambda: FoldedQuery(head, query, canonical, args.temperature), device, args.repeats)
        fast_ms, fast = _timed(lambda: folded(features), device, args.repeats)
        full_ms, full = _timed(lambda: relevancy_full(head, features, query, canonical, args.temperature), device, args.repeats)
        entry = {
            "device_name": torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu",
            "fast_ms_per_query_view": round(fast_ms, 2),
            "full_ms_per_query_view": round(full_ms, 2),
            "speedup": round(full_ms / fast_ms, 2),
            "fold_ms_per_query": round(fold_ms, 3),
            "max_abs_diff": float((fast - full).abs().max()),
        }
        if args.render:
            entry.update(_render_ms(device, args.render, args.width, args.height, args.feature_dim, args.repeats))
        results["devices"][name] = entry
    print(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
