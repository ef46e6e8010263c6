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
    """LangSplatV2's 29×29 average pool (stride 1, padding 14, padding not counted) of an H×W float32 map."""
    import torch
    import torch.nn.functional as F

    x = torch.from_numpy(np.ascontiguousarray(relevancy, np.float32))[None, None]
    return F.avg_pool2d(x, kernel_size=29, stride=1, padding=14, count_include_pad=False)[0, 0].numpy()


def _window_votes(mask: np.ndarray, radius: int, exclude_last: bool) -> tuple[np.ndarray, np.ndarray]:
    """(ones in the window, window size) per pixel for a (2r+1)² window clipped to the image.

    `exclude_last` clips the window end at h−1 / w−1 instead of h / w, LangSplat's off-by-one."""
    h, w = mask.shape
    integral = np.zeros((h + 1, w + 1), np.int64)
    np.cumsum(np.cumsum(mask.astype(np.int64), axis=0), axis=1, out=integral[1:, 1:])
    limit_h, limit_w = (h - 1, w - 1) if exclude_last else (h, w)
    r0 = np.maximum(np.arange(h) - radius, 0)
    r1 = np.minimum(np.arange(h) + radius + 1, limit_h)
    c0 = np.maximum(np.arange(w) - radius, 0)
    c1 = np.minimum(np.arange(w) + radius + 1, limit_w)
    ones = (
        integral[r1[:, None], c1[None, :]] - integral[r0[:, None], c1[None, :]]
        - integral[r1[:, None], c0[None, :]] + integral[r0[:, None], c0[None, :]]
    )
    sizes = (r1 - r0)[:, None] * (c1 - c0)[None, :]
    return ones, sizes


def majority_smooth(mask: np.ndarray) -> np.ndarray:
    """LangSplat's `smooth()` on a binary H×W mask: 1 where ones strictly outnumber zeros in its quirky 7×7 window."""
    mask = np.asarray(mask)
    if mask.ndim != 2 or min(mask.shape) < 2:
        raise ValueError(f"majority_smooth needs an H×W mask with H, W ≥ 2 (LangSplat's window is empty otherwise), got {mask.shape}")
    ones, sizes = _window_votes(mask != 0, 3, exclude_last=True)
    return 2 * ones > sizes


def average_pool_majority(mask: np.ndarray) -> np.ndarray:
    """LangSplatV2's `smooth_cuda`: the 7×7 mean (clipped window) of a binary mask is > 0.5."""
    mask = np.asarray(mask)
    if mask.ndim != 2:
        raise ValueError(f"average_pool_majority needs an H×W mask, got {mask.shape}")
    ones, sizes = _window_votes(mask != 0, 3, exclude_last=False)
    return 2 * ones > sizes


def iou(gt: np.ndarray, pred: np.ndarray) -> float:
    """|gt ∧ pred| / |gt ∨ pred|; 0 when both are empty (the peers would divide 0 by 0)."""
    union = np.logical_or(gt, pred).sum()
    return float(np.logical_and(gt, pred).sum() / union) if union else 0.0
