"""The protocols' filters against straightforward reference loops written from the peers' descriptions."""

import numpy as np
import pytest
import torch

from sadgs.evaluation.filters import (
    average_pool_29,
    average_pool_majority,
    box_filter_30,
    iou,
    majority_smooth,
)


def reference_smooth(mask: np.ndarray) -> np.ndarray:
    """LangSplat's smooth(): window rows max(0,i-3):min(i+4,h-1), argmax of the bincount (ties -> 0)."""
    h, w = mask.shape
    out = np.zeros_like(mask)
    for i in range(h):
        for j in range(w):
            window = mask[max(0, i - 3): min(i + 4, h - 1), max(0, j - 3): min(j + 4, w - 1)]
            out[i, j] = np.argmax(np.bincount(window.reshape(-1)))
    return out


def reference_pool_majority(mask: np.ndarray) -> np.ndarray:
    pooled = torch.nn.AvgPool2d(7, stride=1, padding=3, count_include_pad=False)(torch.from_numpy(mask).float()[None, None])
    return (pooled[0, 0] > 0.5).numpy()


@pytest.mark.parametrize("shape", [(2, 2), (3, 5), (9, 8), (17, 23), (40, 31)])
@pytest.mark.parametrize("density", [0.3, 0.5, 0.7])
def test_majority_smooth_matches_reference_loop(shape, density):
    rng = np.random.default_rng(shape[0] * 100 + shape[1] + int(density * 10))
    mask = (rng.random(shape) < density).astype(np.uint8)
    np.testing.assert_array_equal(majority_smooth(mask), reference_smooth(mask).astype(bool))
    np.testing.assert_array_equal(average_pool_majority(mask), reference_pool_majority(mask))


def test_majority_smooth_tie_goes_to_zero_and_last_row_never_votes():
    # 4×4: pixel (0,0)'s window is rows 0..2, cols 0..2 (9 pixels); (3,3)'s is rows 0..2, cols 0..2 too.
    mask = np.zeros((4, 4), np.uint8)
    mask[3, :] = 1  # the last row is outside every window
    mask[:, 3] = 1  # and so is the last column
    assert not majority_smooth(mask).any()
    # A 2×2 window of two ones and two zeros is a tie (-> 0) in LangSplat's filter.
    tie = np.array([[1, 0, 1], [1, 0, 0], [0, 0, 0]], np.uint8)  # window of (0,0) is tie[0:2, 0:2] = 2 ones / 4
    assert majority_smooth(tie)[0, 0] == False  # noqa: E712
    majority = np.array([[1, 1, 0], [1, 0, 0], [0, 0, 0]], np.uint8)  # 3 ones / 4
    assert majority_smooth(majority).all()  # every window is tie[0:2, 0:2] here (h-1 = w-1 = 2)


def test_majority_smooth_rejects_degenerate_masks():
    with pytest.raises(ValueError):
        majority_smooth(np.ones((1, 5), np.uint8))


def test_box_filter_30_is_reflect101_mean():
    rng = np.random.default_rng(1)
    rel = rng.random((37, 45)).astype(np.float32)
    # reflect-101 padding, window rows i-15 .. i+14 (OpenCV anchor 15 for an even kernel)
    padded = np.pad(rel.astype(np.float64), ((15, 14), (15, 14)), mode="reflect")
    expected = np.array([[padded[i: i + 30, j: j + 30].mean() for j in range(45)] for i in range(37)])
    np.testing.assert_allclose(box_filter_30(rel), expected, atol=1e-5)


def test_average_pool_29_does_not_count_padding():
    rel = np.ones((20, 33), np.float32)
    np.testing.assert_allclose(average_pool_29(rel), 1.0, atol=1e-6)
    rel[0, 0] = 0.0
    out = average_pool_29(rel)
    assert out[0, 0] == pytest.approx(1 - 1 / (15 * 15), abs=1e-6)


def test_average_pool_29_matches_torch():
    rel = np.random.default_rng(2).random((50, 71)).astype(np.float32)
    expected = torch.nn.AvgPool2d(29, stride=1, padding=14, count_include_pad=False)(torch.from_numpy(rel)[None, None])[0, 0]
    np.testing.assert_allclose(average_pool_29(rel), expected.numpy(), rtol=3e-6, atol=0)  # torch sums 841 floats in float32


def test_iou():
    a = np.zeros((4, 4), bool)
    b = np.zeros((4, 4), bool)
    assert iou(a, b) == 0.0
    a[:2] = True
    b[1:3] = True
    assert iou(a, b) == pytest.approx(4 / 12)
