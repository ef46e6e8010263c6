"""The image filters of the published protocols, vectorised and bit-faithful to the peers' code.

- `box_filter_30`: LangSplat's `cv2.filter2D(rel, -1, ones(30, 30) / 900)`, default border (reflect-101).
- `average_pool_29`: LangSplatV2's `AvgPool2d(29, stride 1, padding 14, count_include_pad=False)`.
- `majority_smooth`: LangSplat's `smooth()` 7×7 majority vote, whose window is
  `mask[max(0, i-3):min(i+4, h-1), max(0, j-3):min(j+4, w-1)]` (so the last row and column never vote),
  ties → 0. The original is a Python double loop; here the votes come from an integral image.
- `average_pool_majority`: LangSplatV2's `smooth_cuda`, `AvgPool2d(7, pad 3, count_include_pad=False) > 0.5`,
  the same vote over the full clipped window.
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

    Computed from a float64 integral image (O(1) per pixel; torch's CPU pool takes seconds per megapixel), so
    it is the exact window mean rounded to float32; torch's float32 summation differs by ~1e-6 relative."""
    sums, sizes = _window_sums(np.asarray(relevancy, np.float64), 14, exclude_last=False)
    return (sums / sizes).astype(np.float32)


def _window_sums(values: np.ndarray, radius: int, exclude_last: bool) -> tuple[np.ndarray, np.ndarray]:
    """(sum over the window, window size) per pixel for a (2r+1)² window clipped to the image.

    `exclude_last` clips the window end at h−1 / w−1 instead of h / w, LangSplat's off-by-one. Integer input
    gives exact int64 sums."""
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
    """LangSplatV2's `smooth_cuda`: the 7×7 mean (clipped window) of a binary mask is > 0.5."""
    mask = np.asarray(mask)
    if mask.ndim != 2:
        raise ValueError(f"average_pool_majority needs an H×W mask, got {mask.shape}")
    ones, sizes = _window_sums(mask != 0, 3, exclude_last=False)
    return 2 * ones > sizes


def iou(gt: np.ndarray, pred: np.ndarray) -> float:
    """|gt ∧ pred| / |gt ∨ pred|; 0 when both are empty (the peers would divide 0 by 0)."""
    union = np.logical_or(gt, pred).sum()
    return float(np.logical_and(gt, pred).sum() / union) if union else 0.0
