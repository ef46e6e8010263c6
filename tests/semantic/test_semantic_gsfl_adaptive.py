"""`--semantic.gsfl.gates adaptive`: Gate 1 on the anchors' own scale, the pair margin, background as a target."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from helpers.semantic_tiny_run import make_tiny_run

from sadgs.config import GSFLConfig, RuntimeConfig, demo_preset
from sadgs.run_folder import RunFolder
from sadgs.runtime import resolve_runtime
from sadgs.semantic.gates import (
    BackgroundTarget,
    class_spread,
    nearest_other_score,
    pair_margin,
    relabel_view,
    relative_consistency,
    touching,
)
from sadgs.semantic.stage import run_semantic
from sadgs.semantic.truth import count_truth

TORCH = resolve_runtime(RuntimeConfig(device="cpu", backend="torch"))
SADGS = str(Path(sys.executable).parent / "sadgs")
ADAPTIVE = GSFLConfig(gates="adaptive")


def unit(*rows) -> torch.Tensor:
    return F.normalize(torch.tensor(rows, dtype=torch.float32), dim=-1)


def two_close_anchors(cos: float = 0.8) -> torch.Tensor:
    """Two anchors at cosine `cos` and a third orthogonal to both."""
    return unit([1.0, 0.0, 0.0], [cos, float(np.sqrt(1 - cos * cos)), 0.0], [0.0, 0.0, 1.0])


def test_nearest_other_score_and_the_relative_score_span_the_anchor_gap():
    anchors = two_close_anchors(0.8)
    assert torch.allclose(nearest_other_score(anchors), torch.tensor([0.9, 0.9, 0.5]), atol=1e-6)
    labels = torch.tensor([0, 0])
    score = torch.tensor([0.9, 1.0])  # exactly the other close anchor; exactly its own
    assert torch.allclose(relative_consistency(score, labels, anchors), torch.tensor([0.0, 1.0]), atol=1e-5)


def test_a_swap_between_close_anchors_is_fixed_by_the_adaptive_gate1_only():
    """A pixel labelled 0 whose feature is anchor 1 (cosine 0.8) scores C = 0.9, above the paper's τ_conf: the
    paper's Gate 1 never lets it in; on the anchors' own scale it scores 0 and is relabelled."""
    anchors = two_close_anchors(0.8)
    projected = torch.cat([anchors[1:2], anchors[0:1]])  # pixel 0: wrong (is anchor 1), pixel 1: right
    labels = torch.tensor([0, 0])
    depth = torch.ones(1, 2)
    foreground = torch.tensor([0, 1])
    paper, score = relabel_view(GSFLConfig(), 0.65, projected, labels, depth, foreground, anchors, 100.0)
    assert torch.allclose(score, torch.tensor([0.9, 1.0]), atol=1e-5) and paper.labels.tolist() == [0, 0]
    adaptive, _ = relabel_view(ADAPTIVE, 0.65, projected, labels, depth, foreground, anchors, 100.0)
    assert adaptive.labels.tolist() == [1, 0] and adaptive.candidates.tolist() == [True, False]
    without, _ = relabel_view(GSFLConfig(gates="adaptive", adaptive_without=("relative-gate1",)), 0.65, projected,
                              labels, depth, foreground, anchors, 100.0)
    assert without.labels.tolist() == [0, 0]


def test_pair_margin_is_the_classes_spread_capped_at_half_the_anchor_gap():
    anchors = two_close_anchors(0.8)
    spread = torch.tensor([0.3, 0.1, 0.02])
    margin = pair_margin(anchors, spread)
    assert margin[0, 1] == pytest.approx(min(0.2, 0.5 * (1 - 0.8)), abs=1e-6)  # capped at 0.1
    assert margin[1, 2] == pytest.approx(0.06, abs=1e-6)  # the spread: (0.1 + 0.02) / 2 < (1 − 0) / 2


def test_class_spread_is_each_labels_std_and_the_mean_for_an_absent_class():
    similarity = torch.tensor([[0.9, 0.1], [0.7, 0.2], [0.0, 0.5], [0.1, 0.9]])
    labels = torch.tensor([0, 0, 1, 1])
    spread = class_spread(torch.cat([similarity, torch.zeros(4, 1)], 1), labels, {2: torch.tensor([0.4, 0.6, 0.8])})
    expected = [float(torch.tensor([0.9, 0.7]).std()), float(torch.tensor([0.5, 0.9]).std()), 0.2]
    assert spread.tolist() == pytest.approx(expected, abs=1e-6)
    absent = class_spread(similarity, torch.tensor([0, 0, 0, 0]))
    assert absent[1] == pytest.approx(float(absent[0]))


def bled_view():
    """A 24×24 view: object 0 (depth 2) is the square 6..17 in front of a wall at depth 5; the tracker also gives
    object 0 a 2-px band around it (bled onto the wall) and there is a 2×2 hole in the object whose features look
    like background. Object features = anchor 0, band and hole features = the background's vector."""
    anchors = unit([1.0, 0.0, 0.0], [0.0, 1.0, 0.0])
    background = unit([0.0, 0.0, 1.0])[0]
    depth = torch.full((24, 24), 5.0)
    depth[6:18, 6:18] = 2.0
    tracked = np.zeros((24, 24), bool)
    tracked[4:20, 4:20] = True
    looks_background = tracked.copy()
    looks_background[6:18, 6:18] = False
    looks_background[11:13, 11:13] = True  # the hole, 5 px inside the silhouette
    foreground = torch.from_numpy(np.flatnonzero(tracked))
    projected = torch.where(torch.from_numpy(looks_background.reshape(-1)[foreground.numpy()])[:, None],
                            background.expand(len(foreground), 3), anchors[0].expand(len(foreground), 3))
    projected = projected + 0.01 * torch.randn(projected.shape, generator=torch.Generator().manual_seed(0))
    own = torch.full((50,), 1.0) - 0.02 * torch.rand(50, generator=torch.Generator().manual_seed(1))
    return anchors, BackgroundTarget(background, own), depth, foreground, projected, looks_background, tracked


def test_a_band_bled_over_a_silhouette_goes_to_background_and_a_hole_inside_the_object_does_not():
    anchors, background, depth, foreground, projected, looks_background, tracked = bled_view()
    labels = torch.zeros(len(foreground), dtype=torch.long)
    result, _ = relabel_view(ADAPTIVE, 0.5, projected, labels, depth, foreground, anchors, 24.0, background)
    refined = np.full(24 * 24, -1)
    refined[foreground.numpy()] = result.labels.numpy()
    refined = refined.reshape(24, 24)
    band = looks_background & tracked
    band[11:13, 11:13] = False
    assert (refined[band] == 2).all()  # K = 2: background
    assert (refined[11:13, 11:13] == 0).all()  # the hole touches no silhouette
    assert (refined[6:18, 6:18][~looks_background[6:18, 6:18]] == 0).all()
    off, _ = relabel_view(GSFLConfig(gates="adaptive", adaptive_without=("background",)), 0.5, projected, labels,
                          depth, foreground, anchors, 24.0, background)
    assert not bool((off.labels == 2).any())
    paper, _ = relabel_view(GSFLConfig(), 0.5, projected, labels, depth, foreground, anchors, 24.0, background)
    assert not bool((paper.labels == 2).any())


def test_touching_keeps_only_regions_next_to_an_edge():
    selected = np.zeros((8, 8), bool)
    selected[0:2, 0:3] = True  # touches the edge pixel at (2, 1)
    selected[5:7, 5:7] = True
    edges = np.zeros((8, 8), bool)
    edges[3, 1] = True
    kept = touching(selected, edges)
    assert not kept.any()
    edges[2, 1] = True
    kept = touching(selected, edges)
    assert kept[0:2, 0:3].all() and not kept[5:7, 5:7].any()


def test_a_relabelling_to_background_fixes_pixels_on_true_background_and_breaks_right_ones():
    instance_of_label = np.array([7, 8])
    tracker = np.array([0, 0, 1, 1])
    refined = np.array([2, 2, 2, 1])  # 2 = background
    true_ids = np.array([0, 7, 8, 0])
    counts = count_truth(tracker, refined, true_ids, instance_of_label)
    assert (counts.right, counts.wrong, counts.wrong_on_background) == (2, 2, 2)
    assert (counts.fixed, counts.fixed_on_background, counts.broken) == (1, 1, 2)


def test_lift_rounds_with_adaptive_gates_fix_an_identity_error_the_paper_gate1_stops(tmp_path, minilm):
    """The lifted field's swap case (test_semantic_lift): MiniLM's anchors 0.28 apart keep every wrong pixel above
    the paper's τ_conf. The adaptive Gate 1 measures C on the anchors' own scale and lets the rounds fix it."""
    cfg = demo_preset().semantic
    cfg = dataclasses.replace(cfg, method="lift", gsfl=dataclasses.replace(cfg.gsfl, rounds=3, gates="adaptive"))
    run = make_tiny_run(tmp_path, minilm, camera_x=tuple(np.linspace(-0.2, 0.2, 8)), wrong_views={3})
    run_semantic(run, cfg, TORCH, progress=False)
    truth = json.loads((run / "semantic" / "gsfl_truth.json").read_text())
    wrong = truth["frames"]["frame_03.png"]
    assert wrong["wrong"] > 0 and wrong["fixed"] > 0.75 * wrong["wrong"]
    assert truth["total"]["broken"] <= 0.01 * truth["total"]["right"]


def test_distilled_adaptive_gsfl_trains_and_counts_against_ground_truth(tmp_path, minilm):
    cfg = demo_preset().semantic
    cfg = dataclasses.replace(cfg, iterations=40, gsfl=dataclasses.replace(cfg.gsfl, gates="adaptive"))
    run = make_tiny_run(tmp_path, minilm, camera_x=tuple(np.linspace(-0.2, 0.2, 8)), wrong_views={3})
    metrics = run_semantic(run, cfg, TORCH, progress=False)
    assert metrics["gsfl"] and (run / "semantic" / "gsfl_truth.json").is_file()
    total = json.loads((run / "semantic" / "gsfl_truth.json").read_text())["total"]
    assert total["wrong"] > 0 and "fixed_on_background" in total


@pytest.mark.parametrize(("flags", "message"), [
    (("--semantic.gsfl.adaptive-without", "background"), "applies to --semantic.gsfl.gates adaptive only"),
    (("--semantic.gsfl.gates", "adaptive", "--semantic.gsfl.silhouette-angle", "90"),
     "--semantic.gsfl.silhouette-angle must be between 0 and 90 degrees, got 90"),
])
def test_bad_adaptive_settings_are_one_line_errors(tiny_run, flags, message):
    result = subprocess.run([SADGS, "semantic", str(tiny_run), "--runtime.device", "cpu", *flags],
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 2 and message in result.stderr, result.stderr[-2000:]
    assert len([line for line in result.stderr.splitlines() if line.startswith("sadgs: error:")]) == 1
    assert not RunFolder(tiny_run).is_complete("semantic")
