"""Time `masks_to_id_map` (area filter, overlap matrices, greedy NMS, painting) on a SAM-like candidate set.

    PYTHONPATH=src python benchmarks/mask_nms.py [--masks 300] [--width 960] [--height 544]

Candidates: random blobs of many sizes (5-60% of the image side) plus near-duplicates and parts, as the
automatic generator returns them with a crop layer.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from sadgs.config import PriorsConfig
from sadgs.priors.masks import masks_to_id_map


def candidates(n: int, h: int, w: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[:h, :w]
    masks = np.zeros((n, h, w), dtype=bool)
    for i in range(n):
        if i % 3 == 2:  # a near-duplicate of the previous mask, shifted by a pixel or two
            masks[i] = np.roll(masks[i - 1], rng.integers(1, 3), axis=1)
            continue
        r = rng.uniform(0.02, 0.3) * min(h, w)
        cy, cx = rng.uniform(0, h), rng.uniform(0, w)
        masks[i] = ((yy - cy) / r) ** 2 + ((xx - cx) / (r * rng.uniform(0.5, 2))) ** 2 < 1
    return masks, rng.random(n).astype(np.float32)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--masks", type=int, default=300)
    parser.add_argument("--width", type=int, default=960)
    parser.add_argument("--height", type=int, default=544)
    args = parser.parse_args()
    masks, scores = candidates(args.masks, args.height, args.width)
    cfg = PriorsConfig()
    masks_to_id_map(masks[:10], scores[:10], cfg)  # warm-up
    start = time.perf_counter()
    ids = masks_to_id_map(masks, scores, cfg)
    seconds = time.perf_counter() - start
    print(f"{args.masks} candidates at {args.width}x{args.height}: {ids.max()} segments kept in {seconds:.2f} s")


if __name__ == "__main__":
    main()
