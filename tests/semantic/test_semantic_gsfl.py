"""GSFL pinned on hand-made feature maps whose answers are known."""

import math

import pytest
import torch

from sadgs.config import GSFLConfig
import io

from sadgs.semantic.gates import (
    anchor_similarity,
    consistency_score,
    depth_edge,
    depth_gradient_magnitude,
    refine_labels,
)
from sadgs.semantic.gsfl import AnchorEMA, GeoSemanticFeedback, GSFLSchedule

# Three orthonormal anchors in R^3: cos(x, a_k) is simply the k-th coordinate of the unit x.
ANCHORS = torch.eye(3)


def unit(*xs):
    v = torch.tensor(xs, dtype=torch.float32)
    return v / v.norm()


def pixels(*rows):
    return torch.stack([unit(*r) for r in rows])


# ---- depth gradient -----------------------------------------------------------------------------------
def test_depth_gradient_central_inside_one_sided_at_borders():
    depth = torch.tensor([[0.0, 1.0, 4.0, 9.0]] * 3)  # x² along x, constant along y
    grad = depth_gradient_magnitude(depth)
    # border: 1-0 = 1 and 9-4 = 5; inside: (4-0)/2 = 2 and (9-1)/2 = 4
    torch.testing.assert_close(grad[1], torch.tensor([1.0, 2.0, 4.0, 5.0]))
    ramp = torch.arange(4.0).unsqueeze(1).repeat(1, 5) * 3.0  # 3 units per pixel along y
    diag = ramp + torch.arange(5.0) * 4.0  # and 4 along x
    torch.testing.assert_close(depth_gradient_magnitude(diag), torch.full((4, 5), 5.0))


def test_depth_gradient_of_a_single_row():
    grad = depth_gradient_magnitude(torch.tensor([[0.0, 2.0]]))
    torch.testing.assert_close(grad, torch.tensor([[2.0, 2.0]]))


# ---- consistency --------------------------------------------------------------------------------------
def test_consistency_score_semantic_and_geometric_terms():
    feats = pixels((1, 0, 0), (0, 1, 0), (1, 1, 0))
    labels = torch.tensor([0, 0, 1])
    grad = torch.tensor([0.0, 0.0, 10.0])
    score = consistency_score(anchor_similarity(feats, ANCHORS), labels, grad, depth_lambda=0.1)
    expected = torch.tensor([1.0, 0.5, 0.5 * (1 + 1 / math.sqrt(2)) * math.exp(-1.0)])
    torch.testing.assert_close(score, expected)


# ---- gates --------------------------------------------------------------------------------------------
# Six pixels, all labelled 0 by the tracker, each built to stop at a known gate:
#   p0 agrees with its label (C = 1)                                   → fails gate 1, kept
#   p1 is anchor 1 exactly (s = [0, 1, 0], C = 0.5)                    → relabelled to 1
#   p2 weak evidence: s_k* = 0.5 < τ_acc                               → fails gate 2, kept
#   p3 ambiguous: s = [0, .7, .68] (margin .02 < δ)                    → fails gate 3, kept
#   p4 like p1 but C = 0.7 ≥ τ_conf=0.6 (s0 = 0.4)                     → fails gate 1, kept
#   p5 ambiguous *and* weak: s = [0, .5, .49]                          → fails gates 2 and 3
def gate_pixels():
    def raw(s0, s1, s2):
        rest = max(0.0, 1.0 - s0 * s0 - s1 * s1 - s2 * s2)
        return torch.tensor([s0, s1, s2, math.sqrt(rest)])

    anchors4 = torch.eye(4)[:3]  # a 4th axis absorbs the remaining norm, so the cosines are exact
    feats = torch.stack(
        [raw(1, 0, 0), raw(0, 1, 0), raw(0, 0.5, 0), raw(0, 0.7, 0.68), raw(0.4, 0.9, 0), raw(0, 0.5, 0.49)]
    )
    return feats, anchors4, torch.zeros(6, dtype=torch.long)


def run_gates(**gates):
    feats, anchors, labels = gate_pixels()
    sim = anchor_similarity(feats, anchors)
    score = consistency_score(sim, labels, torch.zeros(6), depth_lambda=0.1)
    return refine_labels(sim, labels, score, tau_conf=0.6, tau_acc=0.6, margin=0.05, **gates)


def test_all_three_gates():
    r = run_gates()
    assert r.candidates.tolist() == [False, True, True, True, False, True]
    assert r.labels.tolist() == [0, 1, 0, 0, 0, 0]
    assert r.changed.tolist() == [False, True, False, False, False, False]
    assert r.update_rate == pytest.approx(1 / 6)


def test_without_gate1_every_foreground_pixel_is_a_candidate():
    r = run_gates(gate1=False)
    assert r.candidates.all()
    # p4 now passes (s_k* = 0.9, margin 0.5); p0's k* is its own label, so it is accepted but unchanged
    assert r.labels.tolist() == [0, 1, 0, 0, 1, 0]
    assert r.accepted.tolist() == [True, True, False, False, True, False]
    assert r.changed.tolist() == [False, True, False, False, True, False]


def test_without_gate2_weak_evidence_is_accepted():
    assert run_gates(gate2=False).labels.tolist() == [0, 1, 1, 0, 0, 0]


def test_without_gate3_ambiguous_winners_are_accepted():
    assert run_gates(gate3=False).labels.tolist() == [0, 1, 0, 1, 0, 0]


def test_without_gates_2_and_3_every_candidate_takes_its_argmax():
    assert run_gates(gate2=False, gate3=False).labels.tolist() == [0, 1, 1, 1, 0, 1]


def test_single_anchor_has_no_runner_up():
    sim = torch.tensor([[0.9], [0.1]])
    r = refine_labels(sim, torch.zeros(2, dtype=torch.long), torch.zeros(2), tau_conf=0.6, tau_acc=0.6, margin=0.05)
    assert r.accepted.tolist() == [True, False] and not r.changed.any()


# ---- schedule -----------------------------------------------------------------------------------------
def test_paper_schedule_boundaries():
    s = GSFLSchedule.from_config(GSFLConfig(), iterations=20_000)
    assert (s.warmup, s.ramp) == (5000, 10_000)
    assert not s.active(4999) and s.active(5000)
    assert s.tau_conf(0) == pytest.approx(0.50)
    assert s.tau_conf(5000) == pytest.approx(0.50)
    assert s.tau_conf(10_000) == pytest.approx(0.575)
    assert s.tau_conf(15_000) == pytest.approx(0.65)
    assert s.tau_conf(19_999) == pytest.approx(0.65)


def test_schedule_scales_with_the_iterations_and_handles_no_ramp():
    s = GSFLSchedule.from_config(GSFLConfig(), iterations=1000)
    assert (s.warmup, s.ramp) == (250, 500)
    assert s.tau_conf(500) == pytest.approx(0.575)
    flat = GSFLSchedule(warmup=0, ramp=0, tau_start=0.5, tau_end=0.65, iterations=10, anchor_every=1)
    assert flat.active(0) and flat.tau_conf(0) == pytest.approx(0.65)


def flat_view(feats):
    """A 1×P view whose depth is flat (geometric factor 1), every pixel foreground."""
    return torch.ones(1, feats.shape[0]), torch.arange(feats.shape[0])


def test_feedback_keeps_tracker_labels_in_warmup():
    feats, anchors, labels = gate_pixels()
    cfg = GSFLConfig(tau_conf_start=0.6, tau_conf_end=0.6, warmup_fraction=0.5, anchor_ema=False)
    loop = GeoSemanticFeedback(cfg, iterations=20, anchors=anchors)
    depth, foreground = flat_view(feats)
    warm = loop(9, 0, feats, labels, depth, foreground)
    assert not warm.active and warm.labels.tolist() == [0] * 6 and warm.update_rate == 0.0
    assert 0 < warm.mean_consistency < 1
    torch.testing.assert_close(warm.targets, anchors[labels])
    live = loop(10, 0, feats, labels, depth, foreground)
    assert live.active and live.labels.tolist() == [0, 1, 0, 0, 0, 0]
    torch.testing.assert_close(live.targets, anchors[live.labels])
    assert labels.tolist() == [0] * 6  # each call starts from the tracker's mask
    assert [r[:3] for r in loop.rows] == [(9, 0, 0), (10, 0, 1)]


def test_relative_depth_term_is_scale_free_and_absolute_is_not():
    depth = torch.tensor([[1.0, 1.0, 2.0, 2.0]] * 2)
    torch.testing.assert_close(depth_edge(depth * 10, "relative"), depth_edge(depth, "relative"))
    torch.testing.assert_close(depth_edge(depth * 10, "absolute"), 10 * depth_edge(depth, "absolute"))
    # |∇D| = 0.5 at the two pixels beside the step, where D = 1 and 2
    assert depth_edge(depth, "relative")[0].tolist() == [0.0, 0.5, 0.25, 0.0]
    assert depth_edge(torch.tensor([[0.0, 1.0]]), "relative")[0].tolist() == [0.0, 1.0]  # D = 0: no Gaussian seen
    # features exactly on their labels' anchors: cos = 1, so C is the geometric factor itself
    loop = GeoSemanticFeedback(GSFLConfig(depth_term="relative", relative_depth_lambda=2.0), 10, torch.eye(3))
    labels = torch.tensor([0, 1, 2, 0])
    result = loop.refine(torch.eye(3)[labels], labels, depth, torch.arange(4), step=0)
    assert result.mean_consistency == pytest.approx(float(torch.exp(-2.0 * torch.tensor([0.0, 0.5, 0.25, 0.0])).mean()))


def run_loop(loop, steps):
    """Feed `loop` one random view per step (drawn from the step number); returns the labels it gave back."""
    given = []
    for step in steps:
        generator = torch.Generator().manual_seed(step)
        feats = torch.randn(12, 3, generator=generator)
        labels = torch.randint(0, 3, (12,), generator=generator)
        depth = torch.rand(3, 4, generator=generator)
        given.append(loop(step, step % 5, feats, labels, depth, torch.arange(12)).labels.tolist())
    return given


def test_anchors_move_after_every_delta_anc_th_active_iteration():
    cfg = GSFLConfig(warmup_fraction=0.25, ramp_fraction=0.5, anchor_every=3, anchor_momentum=0.5)
    loop = GeoSemanticFeedback(cfg, iterations=16, anchors=torch.eye(3))
    assert loop.schedule.warmup == 4
    moved = []
    for step in range(16):
        before = loop.anchors.clone()
        run_loop(loop, [step])
        if not torch.equal(before, loop.anchors):
            moved.append(step)
    assert moved == [6, 9, 12, 15]
    assert [s for s in range(16) if loop.anchor_update_due(s)] == [6, 9, 12, 15]
    off = GeoSemanticFeedback(GSFLConfig(anchor_ema=False, anchor_every=3), 16, torch.eye(3))
    run_loop(off, range(16))
    assert torch.equal(off.anchors, torch.eye(3))


def test_resume_mid_ramp_from_the_state_dict_equals_no_interruption():
    cfg = GSFLConfig(warmup_fraction=0.25, ramp_fraction=0.5, anchor_every=3, anchor_momentum=0.5)
    straight = GeoSemanticFeedback(cfg, 40, torch.eye(3))
    given = run_loop(straight, range(40))
    first = GeoSemanticFeedback(cfg, 40, torch.eye(3))
    head = run_loop(first, range(17))  # stop inside the τ_conf ramp (steps 10..30), between EMA updates
    assert first.schedule.tau_start < first.schedule.tau_conf(16) < first.schedule.tau_end
    assert int(first.ema.counts.sum()) > 0
    buffer = io.BytesIO()
    torch.save(first.state_dict(), buffer)
    buffer.seek(0)
    resumed = GeoSemanticFeedback(cfg, 40, torch.eye(3))
    resumed.load_state_dict(torch.load(buffer, weights_only=True))
    tail = run_loop(resumed, range(17, 40))
    assert head + tail == given
    torch.testing.assert_close(resumed.anchors, straight.anchors, rtol=0, atol=0)
    assert resumed.rows == straight.rows


def test_state_of_another_anchor_table_is_refused():
    loop = GeoSemanticFeedback(GSFLConfig(), 10, torch.eye(3))
    with pytest.raises(ValueError, match="anchors"):
        loop.load_state_dict(GeoSemanticFeedback(GSFLConfig(), 10, torch.eye(4)).state_dict())


# ---- anchor EMA ---------------------------------------------------------------------------------------
def test_anchor_ema_uses_tracked_pixels_of_the_views_since_the_last_update():
    anchors = torch.eye(3)
    ema = AnchorEMA(3, 3)
    # two views: track 0's pixels point along y (scaled: the mean is normalised), track 1 is unseen
    ema.accumulate(torch.tensor([[0.0, 2.0, 0.0]]), torch.tensor([0]))
    ema.accumulate(torch.tensor([[0.0, 4.0, 0.0], [0.0, 0.0, 1.0]]), torch.tensor([0, 2]))
    m = 0.9
    updated = ema.apply(anchors, momentum=m)
    expected0 = torch.tensor([m, 1 - m, 0.0]) / math.hypot(m, 1 - m)
    torch.testing.assert_close(updated[0], expected0)
    torch.testing.assert_close(updated[1], anchors[1])  # no pixels: unchanged
    torch.testing.assert_close(updated[2], anchors[2])  # mean equals the anchor
    assert int(ema.counts.sum()) == 0 and float(ema.sums.abs().sum()) == 0.0


def test_anchor_ema_state_round_trip():
    ema = AnchorEMA(2, 3)
    ema.accumulate(torch.ones(4, 3), torch.tensor([0, 1, 1, 1]))
    other = AnchorEMA(2, 3)
    other.load_state_dict(ema.state_dict())
    assert other.counts.tolist() == [1, 3]
    torch.testing.assert_close(other.sums, ema.sums)


def host_ema_reference(anchors, views, momentum):
    """The EMA as it was computed before it moved onto the device: φ(F) copied to the host in float64."""
    sums = torch.zeros(anchors.shape, dtype=torch.float64)
    counts = torch.zeros(anchors.shape[0], dtype=torch.int64)
    for projected, labels in views:
        sums.index_add_(0, labels, projected.to(torch.float64))
        counts += torch.bincount(labels, minlength=counts.numel())
    seen = counts > 0
    updated = anchors.clone()
    mean = torch.nn.functional.normalize(sums[seen] / counts[seen].unsqueeze(1).to(torch.float64), dim=-1)
    updated[seen] = torch.nn.functional.normalize(momentum * anchors[seen].to(torch.float64) + (1 - momentum) * mean,
                                                  dim=-1).to(anchors.dtype)
    return updated


@pytest.mark.parametrize("device", ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(
    not torch.cuda.is_available(), reason="no CUDA device"))])
def test_anchor_ema_on_the_device_equals_the_host_computation(device):
    generator = torch.Generator().manual_seed(3)
    anchors = torch.nn.functional.normalize(torch.randn(5, 32, generator=generator), dim=-1)
    views = [(torch.randn(200, 32, generator=generator), torch.randint(0, 4, (200,), generator=generator)) for _ in range(3)]
    ema = AnchorEMA(5, 32, device)
    for projected, labels in views:
        ema.accumulate(projected.to(device), labels.to(device))
    assert ema.sums.device.type == device and ema.counts.device.type == device
    updated = ema.apply(anchors.to(device), momentum=0.9)
    assert updated.device.type == device
    expected = host_ema_reference(anchors, views, 0.9)
    torch.testing.assert_close(updated.cpu(), expected, rtol=0, atol=1e-6)
    torch.testing.assert_close(updated[4].cpu(), anchors[4], rtol=0, atol=0)  # label 4 never seen: unchanged
