"""LangSplatV2's float32 AvgPool2d, bit for bit, on the maps where the last bit decides: low-contrast maps whose
values sit a few ulps (~1e-7) around the mask threshold, and flat-topped maps whose maximum is a tie.

Every expectation is computed here directly with torch's `AvgPool2d`, the way LangSplatV2's eval does it; each
case also checks that the exact window mean (float64, the integral image the protocol used before) would have
scored it differently, so the maps do exercise the last bit."""

import numpy as np
import pytest
import torch

from sadgs.evaluation.filters import average_pool_29, average_pool_majority
from sadgs.evaluation.labels import CategoryLabel, FrameLabels
from sadgs.evaluation.protocols import get_protocol, prefiltered, score_frames, segmentation_masks

H, W = 64, 200


def torch_pool(x: np.ndarray, size: int = 29, dtype=torch.float32) -> np.ndarray:
    pool = torch.nn.AvgPool2d(size, stride=1, padding=size // 2, count_include_pad=False)
    return pool(torch.from_numpy(x).to(dtype)[None, None])[0, 0].float().numpy()


def exact_pool(x: np.ndarray) -> np.ndarray:
    """The exact window mean rounded to float32 (what the float64 integral image gave)."""
    return torch_pool(x.astype(np.float64), dtype=torch.float64)


def reference_mask(rel: np.ndarray, thresh: float, pool=torch_pool) -> np.ndarray:
    """LangSplatV2's segmentation step for one level, written with torch ops."""
    t = torch.from_numpy(rel)
    v = 0.5 * (torch.from_numpy(pool(rel)) + t)
    o = v - torch.min(v)
    o = torch.clip((o / (torch.max(o) + 1e-9)) * (1.0 - (-1.0)) + (-1.0), 0, 1)
    smoothed = torch.nn.AvgPool2d(7, stride=1, padding=3, count_include_pad=False)((o > thresh).float()[None, None])
    return (smoothed[0, 0] > 0.5).numpy()


def at_threshold_map(thresh: float, seed: int) -> np.ndarray:
    """0 on the left and 0.9 on the right (min(v) = 0, max(v) set by the right band alone), and in between a
    ramp through the v where clip(2·minmax(v) − 1, 0, 1) crosses `thresh`, one float32 ulp (~6e-8) per
    column plus a ±2 ulp jitter: the mask edge in the ramp hangs on the last bits of the pool."""
    rel = np.zeros((H, W), np.float32)
    rel[:, -40:] = 0.9
    v_max = (np.float32(0.5) * (torch_pool(rel) + rel)).max()
    crossing = np.float32((1 + np.float32(thresh)) / 2 * (v_max + np.float32(1e-9)))
    ulps = np.arange(W)[None, :] - W // 2 + np.random.default_rng(seed).integers(-2, 3, (H, W))
    rel[:, 40:-40] = (crossing + ulps.astype(np.float32) * np.spacing(crossing))[:, 40:-40]
    return rel


def flat_top_map() -> np.ndarray:
    """A plateau of 0.1 (not a dyadic value, so 841 float32 additions round) touching the top border, on 0.05."""
    rel = np.full((H, W), 0.05, np.float32)
    rel[:40, 60:140] = 0.1
    return rel


def low_contrast_map(seed: int) -> np.ndarray:
    """Values 0.5 + k·1e-7 (k = 0..9): the whole map spans ~1e-6."""
    rng = np.random.default_rng(seed)
    return (np.float32(0.5) + rng.integers(0, 10, (H, W)).astype(np.float32) * np.float32(1e-7)).astype(np.float32)


MAPS = {
    "at-threshold": at_threshold_map(0.4, 0),
    "flat-top": flat_top_map(),
    "low-contrast": low_contrast_map(1),
    "random": np.random.default_rng(2).random((H, W)).astype(np.float32),
    "tiny": np.random.default_rng(3).random((5, 3)).astype(np.float32),
    "one-pixel": np.array([[0.3]], np.float32),
}


@pytest.mark.parametrize("name", list(MAPS))
def test_average_pool_29_equals_torch_float32_pool_bit_for_bit(name):
    rel = MAPS[name]
    ours = average_pool_29(rel)
    assert ours.dtype == np.float32 and ours.shape == rel.shape
    np.testing.assert_array_equal(ours.view(np.uint32), torch_pool(rel).view(np.uint32))


def test_average_pool_29_casts_and_copies_like_the_reference():
    rel = MAPS["low-contrast"]
    expected = torch_pool(rel).view(np.uint32)
    # float64 input is the float32 map the reference would hold; views and read-only arrays are fine
    np.testing.assert_array_equal(average_pool_29(rel.astype(np.float64)).view(np.uint32), expected)
    np.testing.assert_array_equal(average_pool_29(np.asfortranarray(rel)).view(np.uint32), expected)
    frozen = rel.copy()
    frozen.flags.writeable = False
    np.testing.assert_array_equal(average_pool_29(frozen).view(np.uint32), expected)
    assert np.array_equal(frozen, rel)  # input untouched
    with pytest.raises(ValueError):
        average_pool_29(np.zeros((2, 4, 4), np.float32))


@pytest.mark.parametrize("name", ["at-threshold", "flat-top", "low-contrast"])
def test_these_maps_tell_the_float32_pool_from_the_exact_mean(name):
    rel = MAPS[name]
    assert (torch_pool(rel) != exact_pool(rel)).any()


def test_a_constant_plateau_is_not_constant_after_the_float32_pool():
    """The exact mean of a plateau is the plateau; torch's sum of 841 (or 435 at the border) float32 copies of
    0.1 is not, and full and clipped windows round differently, which moves ties."""
    pooled = torch_pool(MAPS["flat-top"])
    exact = exact_pool(MAPS["flat-top"])
    inside = np.zeros((H, W), bool)
    inside[:26, 74:126] = True  # windows (clipped at the top) entirely on the plateau
    assert (exact[inside] == np.float32(0.1)).all()
    assert len(np.unique(pooled[inside])) > 1


@pytest.mark.parametrize("protocol_name", ["lerf-ovs-v2", "3d-ovs-v2"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_mask_at_the_threshold_equals_the_torch_reference(protocol_name, seed):
    protocol = get_protocol(protocol_name)
    rel = at_threshold_map(protocol.threshold, seed)
    levels = rel[None]
    _, masks = segmentation_masks(protocol, levels, prefiltered(protocol, levels))
    expected = reference_mask(rel, protocol.threshold)
    np.testing.assert_array_equal(masks[0], expected)
    # the exact-mean pool puts other pixels over the threshold
    assert (reference_mask(rel, protocol.threshold, pool=exact_pool) != expected).any()
    # and the protocol's IoU is that of the reference mask
    gt = np.zeros((H, W), bool)
    gt[:, 40:120] = True
    frame = FrameLabels("f", 0, H, W, {"q": CategoryLabel(gt, np.zeros((1, 4)))})
    q = score_frames(protocol, [frame], lambda f, c: rel, progress=False).pairs[0]
    assert q.iou == np.logical_and(gt, expected).sum() / np.logical_or(gt, expected).sum()


def test_mask_of_a_low_contrast_map_equals_the_torch_reference():
    protocol = get_protocol("lerf-ovs-v2")
    for seed in range(4):
        rel = low_contrast_map(seed)
        _, masks = segmentation_masks(protocol, rel[None], prefiltered(protocol, rel[None]))
        expected = reference_mask(rel, protocol.threshold)
        np.testing.assert_array_equal(masks[0], expected)
        assert (reference_mask(rel, protocol.threshold, pool=exact_pool) != expected).any()


def reference_max_pixels(levels: np.ndarray, pool=torch_pool) -> tuple[int, np.ndarray]:
    """LangSplatV2's localization: pool every level, keep the level with the highest maximum (first on ties),
    return it and its (y, x) pixels equal to that maximum."""
    pooled = np.stack([pool(level) for level in levels])
    best = int(np.argmax(pooled.reshape(len(pooled), -1).max(axis=1)))
    return best, np.argwhere(pooled[best] == pooled[best].max())


def test_localization_on_a_flat_top_follows_the_float32_ties():
    rel = MAPS["flat-top"]
    _, ours = reference_max_pixels(rel[None])
    _, exact = reference_max_pixels(rel[None], pool=exact_pool)
    moved = {tuple(p) for p in exact} - {tuple(p) for p in ours}
    assert moved, "the exact mean ties pixels that the float32 pool does not"
    y, x = sorted(moved)[0]
    y0, x0 = ours[0]
    cases = {  # boxes are x1, y1, x2, y2, borders included
        "on a float32 maximum": (x0, y0, x0, y0),
        "on an exact-mean tie only": (x, y, x, y),
    }
    categories = {k: CategoryLabel(np.zeros((H, W), bool), np.asarray([v], np.float64)) for k, v in cases.items()}
    frame = FrameLabels("f", 0, H, W, categories)
    result = score_frames("lerf-ovs-v2", [frame], lambda f, c: rel, progress=False)
    assert {q.category: q.hit for q in result.pairs} == {"on a float32 maximum": True, "on an exact-mean tie only": False}


def test_localization_level_and_pixels_follow_the_reference_on_tied_levels():
    """Two levels whose plateaus have the same value, one touching the border: the exact means tie (the first
    level wins); the float32 pool of the border's clipped windows rounds higher, so the flat-top level wins."""
    flat = MAPS["flat-top"]
    other = np.full((H, W), 0.05, np.float32)
    other[10:60, 20:120] = 0.1  # interior plateau: full windows only
    for levels in (np.stack([flat, other]), np.stack([other, flat])):
        level, pixels = reference_max_pixels(levels)
        exact_level, exact_pixels = reference_max_pixels(levels, pool=exact_pool)
        assert exact_level == 0 and len(exact_pixels) > len(pixels)
        filtered = prefiltered(get_protocol("lerf-ovs-v2"), levels)
        best = int(np.argmax(filtered.reshape(2, -1).max(axis=1)))
        assert best == level
        np.testing.assert_array_equal(np.argwhere(filtered[best] == filtered[best].max()), pixels)
        (y, x), (ey, ex) = pixels[0], exact_pixels[-1]
        boxes = {"float32 max": (x, y, x, y), "exact-mean max": (ex, ey, ex, ey)}
        categories = {k: CategoryLabel(np.zeros((H, W), bool), np.asarray([v], np.float64)) for k, v in boxes.items()}
        result = score_frames("lerf-ovs-v2", [FrameLabels("f", 0, H, W, categories)], lambda f, c: levels, progress=False)
        assert {q.category: (q.hit, q.localization_level) for q in result.pairs} == {
            "float32 max": (True, level), "exact-mean max": (False, level)}


@pytest.mark.parametrize("density", [0.45, 0.5, 0.55])
def test_average_pool_majority_equals_torch_smooth_cuda(density):
    rng = np.random.default_rng(int(density * 100))
    for shape in [(1, 1), (3, 7), (H, W)]:
        mask = rng.random(shape) < density
        pooled = torch.nn.AvgPool2d(7, stride=1, padding=3, count_include_pad=False)(torch.from_numpy(mask).float()[None, None])
        np.testing.assert_array_equal(average_pool_majority(mask), (pooled[0, 0] > 0.5).numpy())
