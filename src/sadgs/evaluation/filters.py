"""The image filters of the published protocols, vectorised and bit-faithful to the peers' code.

- `box_filter_30`: LangSplat's `cv2.filter2D(rel, -1, ones(30, 30) / 900)`, default border (reflect-101).
- `average_pool_29`: LangSplatV2's `AvgPool2d(29, stride 1, padding 14, count_include_pad=False)`, computed by
  torch's own float32 pool, because the pooled map is thresholded and argmaxed and the last bit decides.
- `majority_smooth`: LangSplat's `smooth()` 7×7 majority vote, whose window is
  `mask[max(0, i-3):min(i+4, h-1), max(0, j-3):min(j+4, w-1)]` (so the last row and column never vote),
  ties → 0. The original is a Python double loop; here the votes come from an integral image.
- `average_pool_majority`: LangSplatV2's `smooth_cuda`, `AvgPool2d(7, pad 3, count_include_pad=False) > 0.5`,
  the same vote over the full clipped window (exact integer counting reproduces the float32 pool's decision).
"""

from __future__ import annotations

import numpy as np


def box_filter_30(relevancy: np.ndarray) -> np.ndarray:
    """LangSplat's 30×30 mean filter of an H×W float32 map (OpenCV, reflect-101 border, anchor at (15, 15))."""
    import cv2

    kernel = np.ones((30, 30)) / 900.0
    return cv2.filter2D(np.ascontiguousarray(relevancy, np.float32), -1, kernel)


def average_pool_29(relevancy: np.ndarray) -> np.ndarray:
    """LangSplatV2's 29×29 average pool (stride 1, padding 14, padding not counted) of an H×W float32 map.

    LangSplatV2 (`eval_lerf.py`, `eval_3d_ovs.py`) pools the raw float32 relevancy, before any normalisation,
    as a 1×1×H×W tensor for the mask (an L×1×H×W batch for localization, which pools each plane alike) on
    CUDA, and thresholds / argmaxes the result, so this runs the same `torch.nn.functional.avg_pool2d` in
    float32 on the CPU. Each output is the float32 sum of the clipped window, accumulated in row-major order,
    divided once by the window's pixel count.

    What is bit-identical: the output equals torch's CPU `AvgPool2d(29, 1, 14, count_include_pad=False)` of
    the float32 map bit for bit (it is that call; the tests check it). Against the reference's CUDA run:
    torch's CUDA kernel (`avg_pool2d_out_cuda_frame`) uses the same window, the same row-major order in a
    float32 accumulator and the same single division, so the bits should agree too, but that was read from
    the kernels, not verified on a GPU, and a torch build that reorders either kernel's sum may move an ulp.
    What is not: the exact window mean (the float64 integral image this replaces) differs from the float32
    sum by a few 1e-7 relative, enough to flip pixels at the mask threshold and to move tied maxima.

    Cost: ≈0.3 s for a 1000×730 map on 2 CPU cores (841 additions per pixel; the integral image took 0.05 s).
    """
    import torch

    relevancy = np.asarray(relevancy)
    if relevancy.ndim != 2:
        raise ValueError(f"average_pool_29 needs an H×W map, got {relevancy.shape}")
    values = np.array(relevancy, np.float32, order="C", copy=True)
    with torch.no_grad():
        pooled = torch.nn.functional.avg_pool2d(
            torch.from_numpy(values)[None, None], 29, stride=1, padding=14, count_include_pad=False
        )
    return pooled[0, 0].numpy()


def _window_sums(values: np.ndarray, radius: int, exclude_last: bool) -> tuple[np.ndarray, np.ndarray]:
    """(sum over the window, window size) per pixel for a (2r+1)² window clipped to the image.

    `exclude_last` clips the window end at h−1 / w−1 instead of h / w, LangSplat's off-by-one. Integer input
    gives exact int64 sums (the majority filters use it for 0/1 masks only)."""
    h, w = values.shape
    dtype = np.float64 if np.issubdtype(values.dtype, np.floating) else np.int64
    limit_h, limit_w = (h - 1, w - 1) if exclude_last else (h, w)
    r0 = np.maximum(np.arange(h) - radius, 0)
    r1 = np.minimum(np.arange(h) + radius + 1, limit_h)
    c0 = np.maximum(np.arange(w) - radius, 0)
    c1 = np.minimum(np.arange(w) + radius + 1, limit_w)
    # separable: prefix sums down the columns give the row-window sums, then along the rows
    down = np.zeros((h + 1, w), dtype)
    np.cumsum(values, axis=0, dtype=dtype, out=down[1:])
    row_window = down[r1] - down[r0]
    across = np.zeros((h, w + 1), dtype)
    np.cumsum(row_window, axis=1, out=across[:, 1:])
    sums = across[:, c1] - across[:, c0]
    sizes = (r1 - r0)[:, None] * (c1 - c0)[None, :]
    return sums, sizes


def majority_smooth(mask: np.ndarray) -> np.ndarray:
    """LangSplat's `smooth()` on a binary H×W mask: 1 where ones strictly outnumber zeros in its quirky 7×7 window."""
    mask = np.asarray(mask)
    if mask.ndim != 2 or min(mask.shape) < 2:
        raise ValueError(f"majority_smooth needs an H×W mask with H, W ≥ 2 (LangSplat's window is empty otherwise), got {mask.shape}")
    ones, sizes = _window_sums(mask != 0, 3, exclude_last=True)
    return 2 * ones > sizes


def average_pool_majority(mask: np.ndarray) -> np.ndarray:
    """LangSplatV2's `smooth_cuda`: the 7×7 mean (clipped window) of a binary mask is > 0.5.

    Bit-faithful without running the pool: torch (CPU or CUDA) sums k ≤ 49 ones exactly in float32 and rounds
    k / n once; k / n ≠ ½ lies at least 1/98 from ½, far beyond float32 rounding, and k / n = ½ is exact, so
    `float32(k / n) > 0.5` ⇔ 2k > n, which is what is counted here in integers."""
    mask = np.asarray(mask)
    if mask.ndim != 2:
        raise ValueError(f"average_pool_majority needs an H×W mask, got {mask.shape}")
    ones, sizes = _window_sums(mask != 0, 3, exclude_last=False)
    return 2 * ones > sizes


def iou(gt: np.ndarray, pred: np.ndarray) -> float:
    """|gt ∧ pred| / |gt ∨ pred|; 0 when both are empty (the peers would divide 0 by 0)."""
    union = np.logical_or(gt, pred).sum()
    return float(np.logical_and(gt, pred).sum() / union) if union else 0.0
