"""Protocols on hand-made maps whose scores are known, and against plain reference code of the peers' steps."""

import cv2
import numpy as np
import pytest
import torch

from sadgs.errors import SadgsError
from sadgs.evaluation.labels import CategoryLabel, FrameLabels
from sadgs.evaluation.protocols import PROTOCOLS, get_protocol, jaccard_per_class, score_frames

H, W = 40, 100


def band(c0, c1, h=H, w=W):
    """A full-height band of ones in columns c0..c1 (inclusive)."""
    m = np.zeros((h, w), np.float32)
    m[:, c0: c1 + 1] = 1.0
    return m


def frame(name, categories, h=H, w=W, index=0):
    return FrameLabels(name, index, h, w, categories)


def label(mask, boxes=((0, 0, 0, 0),)):
    return CategoryLabel(np.asarray(mask, bool), np.asarray(boxes, np.float64).reshape(-1, 4))


def maps_from(table):
    return lambda f, c: table.get((f.name, c))


OPEN = ["lerf-ovs", "lerf-ovs-v2", "mip360-gags", "3d-ovs-v2"]


@pytest.mark.parametrize("name", OPEN)
def test_map_equal_to_gt_band_scores_one_and_shifted_band_scores_its_overlap(name):
    gt = band(0, 39)
    frames = [frame("f1", {"exact": label(gt), "shifted": label(gt)})]
    result = score_frames(name, frames, maps_from({("f1", "exact"): gt, ("f1", "shifted"): band(10, 49)}), progress=False)
    ious = {q.category: q.iou for q in result.pairs}
    assert ious["exact"] == 1.0
    assert ious["shifted"] == pytest.approx(30 / 50)
    assert result.miou == pytest.approx((1 + 0.6) / 2)


def test_miou_is_the_mean_over_pairs_not_over_frames():
    gt = band(0, 39)
    frames = [
        frame("a", {"q1": label(gt)}),
        frame("b", {"q1": label(gt), "q2": label(gt)}),
    ]
    table = {("a", "q1"): gt, ("b", "q1"): band(10, 49), ("b", "q2"): band(10, 49)}
    result = score_frames("lerf-ovs", frames, maps_from(table), progress=False)
    assert result.miou == pytest.approx((1 + 0.6 + 0.6) / 3)
    assert result.per_category()["q2"] == {"miou": pytest.approx(0.6), "localization_accuracy": 0.0, "pairs": 1}


def max_pixels(rel, protocol):
    """Pixels at the maximum of the filtered map, computed directly with the peers' own operations."""
    if protocol == "lerf-ovs":
        filtered = cv2.filter2D(rel, -1, np.ones((30, 30)) / 900)
    else:
        filtered = torch.nn.AvgPool2d(29, 1, 14, count_include_pad=False)(torch.from_numpy(rel)[None, None])[0, 0].numpy()
    ys, xs = np.nonzero(filtered == filtered.max())
    return xs, ys


@pytest.mark.parametrize("name", ["lerf-ovs", "lerf-ovs-v2"])
def test_localization_hits_on_inclusive_box_borders_and_misses_one_pixel_off(name):
    yy, xx = np.mgrid[0:H, 0:W]
    rel = np.exp(-((xx - 63.3) ** 2 + (yy - 17.6) ** 2) / 50.0).astype(np.float32)
    xs, ys = max_pixels(rel, name)
    x0, y0, x1, y1 = xs.min(), ys.min(), xs.max(), ys.max()
    cases = {
        "left border": [(x0 - 5, y0 - 5), (x0, y1 + 5)],     # box whose right edge is the leftmost max pixel
        "corners swapped": [(x1 + 3, y1 + 3), (x1, y1)],      # corners in any order, top-left edge on the max
        "just left": [(0, 0), (x0 - 1, H - 1)],
        "just above": [(0, 0), (W - 1, y0 - 1)],
        "second box hits": [(0, 0), (1, 1), (x0, y0), (x1, y1)],
    }
    categories = {k: label(np.zeros((H, W)), np.asarray(v, np.float64).reshape(-1, 4)) for k, v in cases.items()}
    result = score_frames(name, [frame("f", categories)], lambda f, c: rel, progress=False)
    hits = {q.category: q.hit for q in result.pairs}
    assert hits == {"left border": True, "corners swapped": True, "just left": False, "just above": False, "second box hits": True}
    assert result.localization_accuracy == pytest.approx(3 / 5)


def test_level_rules():
    gt = band(0, 39)
    weak_exact, strong_shifted = 0.5 * gt, band(10, 49)
    levels = np.stack([weak_exact, strong_shifted])
    frames = [frame("f", {"q": label(gt)})]
    # LangSplat: the level with the highest max of v wins (level 1 here: its max is 1, level 0's is 0.5)
    q = score_frames("lerf-ovs", frames, lambda f, c: levels, progress=False).pairs[0]
    assert (q.level, q.localization_level, q.iou) == (1, 1, pytest.approx(0.6))
    # one level: the level rule is moot
    q = score_frames("lerf-ovs", frames, lambda f, c: gt[None], progress=False).pairs[0]
    assert (q.level, q.iou) == (0, 1.0)
    # LangSplatV2 3D-OVS: only levels 1.. compete (level 0 scores 0), by mean v inside the mask
    q = score_frames("3d-ovs-v2", frames, lambda f, c: np.stack([gt, 0.9 * gt, band(10, 49)]), progress=False).pairs[0]
    assert q.level == 2  # level 2's mask mean (1 deep inside, 0.75 at the edges) beats level 1's (0.9 scale)
    q = score_frames("3d-ovs-v2", frames, lambda f, c: np.stack([band(10, 49), gt]), progress=False).pairs[0]
    assert (q.level, q.iou) == (1, 1.0)


def reference_lerf_iou(rel, gt, thresh=0.4):
    """LangSplat's activate_stream for one level, written out plainly (torch ops, loop smooth)."""
    t = torch.from_numpy(rel)
    avg = torch.from_numpy(cv2.filter2D(rel, -1, np.ones((30, 30)) / 900))
    v = 0.5 * (avg + t)
    o = v - torch.min(v)
    o = o / (torch.max(o) + 1e-9)
    o = torch.clip(o * (1.0 - (-1.0)) + (-1.0), 0, 1)
    mask = (o.numpy() > thresh).astype(np.uint8)
    h, w = mask.shape
    smoothed = mask.copy()
    for i in range(h):
        for j in range(w):
            square = mask[max(0, i - 3): min(i + 4, h - 1), max(0, j - 3): min(j + 4, w - 1)]
            smoothed[i, j] = np.argmax(np.bincount(square.reshape(-1)))
    return np.logical_and(gt, smoothed).sum() / np.logical_or(gt, smoothed).sum()


def test_lerf_ovs_matches_reference_on_random_maps():
    rng = np.random.default_rng(7)
    h, w = 36, 48
    yy, xx = np.mgrid[0:h, 0:w]
    gt = (xx - 20) ** 2 + (yy - 15) ** 2 < 120
    for seed in range(4):
        noise = cv2.GaussianBlur(rng.random((h, w)).astype(np.float32), (0, 0), 3)
        rel = (0.6 * gt + noise).astype(np.float32)
        q = score_frames("lerf-ovs", [frame("f", {"q": label(gt)}, h, w)], lambda f, c: rel, progress=False).pairs[0]
        assert q.iou == pytest.approx(reference_lerf_iou(rel, gt), abs=1e-12)


def test_closed_set_matches_sklearn():
    sklearn_metrics = pytest.importorskip("sklearn.metrics")
    rng = np.random.default_rng(3)
    h, w, classes = 12, 10, ["apple", "banana", "cherry", "date"]
    gt_ids = rng.integers(0, 3, (h, w))  # "date" never in GT
    categories = {c: CategoryLabel(gt_ids == k) for k, c in enumerate(classes)}
    categories["banana"].mask[0, :] = True  # overlapping GT rows always count as wrong
    scores = {c: rng.random((h, w)).astype(np.float32) for c in classes}
    scores["date"][:] = -1.0  # never predicted: absent from both -> IoU 0 (zero_division)
    result = score_frames("3d-ovs", [frame("00", categories, h, w)], lambda f, c: scores[c], progress=False)
    pred = np.stack([scores[c] for c in classes]).argmax(0).reshape(-1)
    onehot = np.eye(len(classes), dtype=int)[pred]
    gt = np.stack([categories[c].mask.reshape(-1) for c in classes], 1).astype(int)
    expected = sklearn_metrics.jaccard_score(gt, onehot, average=None, zero_division=0)
    np.testing.assert_allclose([q.iou for q in result.pairs], expected)
    assert result.pixel_accuracy == pytest.approx(sklearn_metrics.accuracy_score(gt, onehot))
    assert result.miou == pytest.approx(np.mean(expected))
    assert result.pairs[-1].iou == 0.0


def test_jaccard_hand_made():
    gt = np.array([[1, 0], [1, 0], [0, 0]], bool)
    pred = np.array([[1, 0], [0, 0], [0, 0]], bool)
    np.testing.assert_allclose(jaccard_per_class(gt, pred), [0.5, 0.0])


def test_missing_maps_score_zero():
    gt = band(0, 39)
    frames = [frame("f", {"a": label(gt), "b": label(gt)})]
    result = score_frames("lerf-ovs", frames, maps_from({("f", "a"): gt}), progress=False)
    b = result.pairs[1]
    assert (b.iou, b.hit, b.missing, b.level) == (0.0, False, True, -1)
    assert result.n_missing == 1 and result.miou == pytest.approx(0.5)
    closed = {"a": CategoryLabel(gt.astype(bool)), "b": CategoryLabel(~gt.astype(bool))}
    result = score_frames("3d-ovs", [frame("00", closed)], lambda f, c: gt if c == "a" else None, progress=False)
    # the missing class is never predicted, so every pixel goes to "a" (40 of 100 columns are a's)
    assert [q.iou for q in result.pairs] == [pytest.approx(0.4), 0.0] and result.pairs[1].missing
    assert result.pixel_accuracy == pytest.approx(0.4)


def test_bad_maps_and_protocol_names():
    frames = [frame("f", {"a": label(band(0, 39))})]
    with pytest.raises(SadgsError, match="does not match the label size 40×100"):
        score_frames("lerf-ovs", frames, lambda f, c: np.zeros((40, 99), np.float32), progress=False)
    with pytest.raises(SadgsError, match="one level, got 3"):
        score_frames("mip360-gags", frames, lambda f, c: np.zeros((3, 40, 100), np.float32), progress=False)
    with pytest.raises(SadgsError, match="NaN"):
        score_frames("lerf-ovs", frames, lambda f, c: np.full((40, 100), np.nan, np.float32), progress=False)
    with pytest.raises(SadgsError, match="unknown protocol 'lerf'.*lerf-ovs, lerf-ovs-v2, mip360-gags, 3d-ovs, 3d-ovs-v2"):
        get_protocol("lerf")
    assert set(PROTOCOLS) == {"lerf-ovs", "lerf-ovs-v2", "mip360-gags", "3d-ovs", "3d-ovs-v2"}
