"""GSFL's pure operations on one training view (paper §GSFL, Algorithm 1): the geometric term, the consistency
score, the three gates and their adaptive form. No state, no schedule, no ground truth: `gsfl.GeoSemanticFeedback`
(the distilled loop) and `lift.LiftState` (the lifted field's rounds) call them.

Everything here works on the foreground pixels Ω of one training view, flattened to P rows:
`projected` (P, D) = the rendered feature in text space at those pixels, `labels` (P,) = the tracker's class at
each pixel as an index into the anchor table (K, D). Background pixels never enter: GSFL only relabels
foreground pixels. The paper's gates relabel only to another anchor; the adaptive gates may also relabel to
background, label K.

Depth gradient (the geometric term's |∇D|): `torch.gradient` on the rendered expected depth with unit
pixel spacing, i.e. central differences (D[i+1] − D[i−1]) / 2 inside the image and one-sided first
differences (D[1] − D[0], D[-1] − D[-2]) on the border rows/columns; |∇D| = sqrt(dx² + dy²) in scene
units per pixel (an image one pixel wide or high has a zero derivative along that axis). The depth is
the rasterizer's Σw·z/Σw, so it is in the scene's own units.

Adaptive gates (`GSFLConfig.gates = "adaptive"`), each a rule on the view and the run's own vectors:
- relative Gate 1: a pixel of label k whose feature is exactly the nearest other target j's vector scores
  c_k = (1 + max_j≠k cos(v_k, v_j))/2, a perfect one 1; Gate 1 compares C̃ = (C − c_k)/(1 − c_k), C on that
  scale, with the paper's τ_conf ramp, so a swap between similar anchors can become a candidate;
- pair margin: Gate 3's δ for the best target a and the runner-up b is min((σ_a + σ_b)/2, (1 − cos(v_a, v_b))/2),
  σ_j the standard deviation of cos(φ(F), v_j) over the view's pixels labelled j (the mean over the present
  classes for an absent one): the runner-up must trail by the classes' typical fluctuation, but never by more
  than half of what a pixel exactly at v_a clears;
- background target: the background's vector (the preset's background target, or the normalised mean feature
  of the view's tracker-background pixels) joins the anchors as target K; a pixel may take it only when the
  connected region (8-neighbours) of pixels it shares that choice with touches a depth silhouette,
  |∇D|/D > tan(silhouette_angle)/f: a mask that bled over an object's outline, not a hole inside an object.

Geometric term (`GSFLConfig.depth_term`): `absolute` is the paper's exp(−λ|∇D|) with λ = 0.1, set for
COLMAP-scale scenes, so the same λ means something else in a scene of another scale; `relative` is
exp(−λ_rel |∇D|/D), the depth step per pixel as a fraction of the depth there, which does not change
when the scene is scaled (a pixel where D ≤ 0, i.e. no Gaussian seen, gets |∇D|/D = 0).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from sadgs.config import GSFLConfig


# ---- consistency score ------------------------------------------------------------------------------
def depth_gradient_magnitude(depth: torch.Tensor) -> torch.Tensor:
    """|∇D| of an H×W depth map (stencil and border rule in the module docstring)."""
    if depth.ndim != 2:
        raise ValueError(f"depth must be H×W, got shape {tuple(depth.shape)}")
    dy = torch.gradient(depth, dim=0)[0] if depth.shape[0] > 1 else torch.zeros_like(depth)
    dx = torch.gradient(depth, dim=1)[0] if depth.shape[1] > 1 else torch.zeros_like(depth)
    return torch.sqrt(dx * dx + dy * dy)


def depth_edge(depth: torch.Tensor, term: str) -> torch.Tensor:
    """The H×W quantity the geometric factor exp(−λ·edge) is taken of: |∇D| (`absolute`) or |∇D|/D (`relative`)."""
    gradient = depth_gradient_magnitude(depth)
    if term == "absolute":
        return gradient
    if term == "relative":
        return torch.where(depth > 0, gradient / depth.clamp_min(1e-12), torch.zeros_like(gradient))
    raise ValueError(f"unknown depth term {term!r} (absolute or relative)")


def geometric_lambda(cfg: GSFLConfig) -> float:
    """λ of the configured geometric term: `depth_lambda` (absolute) or `relative_depth_lambda` (relative)."""
    return cfg.depth_lambda if cfg.depth_term == "absolute" else cfg.relative_depth_lambda


def anchor_similarity(projected: torch.Tensor, anchors: torch.Tensor) -> torch.Tensor:
    """(P, K) cosine similarity between each pixel's φ(F) and every anchor."""
    return F.normalize(projected, dim=-1, eps=1e-8) @ F.normalize(anchors, dim=-1, eps=1e-8).T


def consistency_score(
    similarity: torch.Tensor, labels: torch.Tensor, depth_edge: torch.Tensor, depth_lambda: float
) -> torch.Tensor:
    """C = (1 + cos(φ(F), a_M2D)) / 2 · exp(−λ · edge), per foreground pixel (P,); edge = |∇D| or |∇D|/D."""
    own = similarity.gather(1, labels.long().unsqueeze(1)).squeeze(1)
    return 0.5 * (1.0 + own) * torch.exp(-depth_lambda * depth_edge)


# ---- three gates ------------------------------------------------------------------------------------
@dataclass
class Refinement:
    """The outcome of Algorithm 1 on one view's foreground pixels."""

    labels: torch.Tensor
    """(P,) refined label M' (anchor indices)."""
    candidates: torch.Tensor
    """(P,) bool: passed Gate 1 (or every pixel when Gate 1 is off)."""
    accepted: torch.Tensor
    """(P,) bool: passed all enabled gates (M'(u,v) ← k*)."""
    changed: torch.Tensor
    """(P,) bool: accepted and k* differs from the tracker's label: the relabelled pixels."""
    acceptance: torch.Tensor
    """(P,) bool: s_k* ≥ τ_acc (the Gate 2 test, whether or not Gate 2 is enabled)."""
    clear_margin: torch.Tensor
    """(P,) bool: s_k* − s_(2) ≥ δ (the Gate 3 test, whether or not Gate 3 is enabled)."""

    @property
    def update_rate(self) -> float:
        """Fraction of the foreground pixels whose label changed."""
        n = self.changed.numel()
        return float(self.changed.sum()) / n if n else 0.0


def refine_labels(
    similarity: torch.Tensor,
    labels: torch.Tensor,
    consistency: torch.Tensor,
    *,
    tau_conf: float,
    tau_acc: float,
    margin: float | torch.Tensor,
    gate1: bool = True,
    gate2: bool = True,
    gate3: bool = True,
) -> Refinement:
    """Algorithm 1, vectorised: M' starts as the tracker's labels; a pixel takes k* = argmax_k s_k when
    (Gate 1) C < τ_conf, (Gate 2) s_k* ≥ τ_acc and (Gate 3) s_k* − s_(2) ≥ δ. A disabled gate passes
    every pixel. With a single anchor there is no runner-up, so Gate 3 passes (s_(2) = −∞). `margin` is one δ,
    or a (T, T) table of δ per (k*, runner-up) pair."""
    labels = labels.long()
    n_pixels, n_anchors = similarity.shape
    if n_anchors >= 2:
        top2 = similarity.topk(2, dim=1)
        best, second = top2.values[:, 0], top2.values[:, 1]
        k_star, runner_up = top2.indices[:, 0], top2.indices[:, 1]
    else:
        best = similarity[:, 0]
        second = torch.full_like(best, float("-inf"))
        k_star = runner_up = torch.zeros(n_pixels, dtype=torch.long, device=similarity.device)
    if isinstance(margin, torch.Tensor):
        margin = margin[k_star, runner_up]
    everyone = torch.ones(n_pixels, dtype=torch.bool, device=similarity.device)
    candidates = consistency < tau_conf if gate1 else everyone
    acceptance = best >= tau_acc
    clear_margin = best - second >= margin
    accepted = candidates
    if gate2:
        accepted = accepted & acceptance
    if gate3:
        accepted = accepted & clear_margin
    refined = torch.where(accepted, k_star, labels)
    return Refinement(refined, candidates, accepted, accepted & (k_star != labels), acceptance, clear_margin)


def score_view(cfg: GSFLConfig, projected: torch.Tensor, labels: torch.Tensor, depth: torch.Tensor,
               foreground: torch.Tensor, anchors: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(similarity (P, K) to the anchors, C (P,)) of one view's Ω with the configured geometric term."""
    edge = depth_edge(depth, cfg.depth_term).reshape(-1)[foreground]
    similarity = anchor_similarity(projected, anchors)
    return similarity, consistency_score(similarity, labels, edge, geometric_lambda(cfg))


# ---- adaptive gates ---------------------------------------------------------------------------------
ADAPTIVE_PARTS = ("relative-gate1", "pair-margin", "background")


def adaptive_parts(cfg: GSFLConfig) -> frozenset[str]:
    """The adaptive parts this config runs: none under the paper's gates, else all but `adaptive_without`."""
    return frozenset() if cfg.gates == "paper" else frozenset(ADAPTIVE_PARTS) - set(cfg.adaptive_without)


@dataclass
class BackgroundTarget:
    """The background as a relabel target in one view: its (D,) vector and the (S,) cosines of the view's
    tracker-background pixels' features to it (their spread sets its margins)."""

    vector: torch.Tensor
    own_similarity: torch.Tensor


def nearest_other_score(vectors: torch.Tensor) -> torch.Tensor:
    """(T,) c_k = (1 + max_j≠k cos(v_k, v_j))/2: the consistency of a pixel of label k whose feature is exactly
    the nearest other target's vector (0.5 when there is no other)."""
    unit = F.normalize(vectors, dim=-1, eps=1e-8)
    cos = unit @ unit.T
    cos.fill_diagonal_(float("-inf"))
    nearest = cos.max(dim=1).values if len(vectors) > 1 else torch.zeros(len(vectors), device=vectors.device)
    return 0.5 * (1.0 + nearest)


def relative_consistency(score: torch.Tensor, labels: torch.Tensor, vectors: torch.Tensor) -> torch.Tensor:
    """C̃ = (C − c_k)/(1 − c_k) per pixel: 0 where C is what the nearest other target's vector scores, 1 at C = 1."""
    ceiling = nearest_other_score(vectors)[labels.long()]
    return (score - ceiling) / (1.0 - ceiling).clamp_min(1e-6)


def class_spread(similarity: torch.Tensor, labels: torch.Tensor, extra: dict[int, torch.Tensor] | None = None) -> torch.Tensor:
    """(T,) σ_j = std of similarity[:, j] over the pixels labelled j (`extra`: column → more such cosines); a
    class with fewer than two pixels gets the mean σ of the others (0 when none has two)."""
    n_targets = similarity.shape[1]
    spread = torch.full((n_targets,), float("nan"), dtype=similarity.dtype, device=similarity.device)
    own = similarity.gather(1, labels.long().unsqueeze(1)).squeeze(1)
    for j in torch.unique(labels).tolist():
        values = own[labels == j]
        if values.numel() >= 2:
            spread[j] = values.std()
    for j, values in (extra or {}).items():
        if values.numel() >= 2:
            spread[j] = values.std()
    known = ~torch.isnan(spread)
    fill = spread[known].mean() if bool(known.any()) else torch.zeros((), dtype=spread.dtype, device=spread.device)
    return torch.where(known, spread, fill)


def pair_margin(vectors: torch.Tensor, spread: torch.Tensor) -> torch.Tensor:
    """(T, T) δ(a, b) = min((σ_a + σ_b)/2, (1 − cos(v_a, v_b))/2)."""
    unit = F.normalize(vectors, dim=-1, eps=1e-8)
    return torch.minimum(0.5 * (spread[:, None] + spread[None, :]), 0.5 * (1.0 - unit @ unit.T))


def silhouette(depth: torch.Tensor, focal: float, angle_degrees: float) -> torch.Tensor:
    """H×W bool: |∇D|/D > tan(angle)/f, a depth step steeper than a surface seen `angle_degrees` from its normal."""
    return depth_edge(depth, "relative") > np.tan(np.radians(angle_degrees)) / focal


def touching(selected: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """H×W bool: the 8-connected regions of `selected` that contain or border an `edges` pixel."""
    from scipy import ndimage

    eight = np.ones((3, 3), bool)
    regions, count = ndimage.label(selected, structure=eight)
    if count == 0:
        return np.zeros_like(selected)
    near = ndimage.binary_dilation(edges, structure=eight)
    keep = np.zeros(count + 1, bool)
    keep[np.unique(regions[near & selected])] = True
    keep[0] = False
    return keep[regions]


def relabel_view(
    cfg: GSFLConfig,
    tau_conf: float,
    projected: torch.Tensor,
    labels: torch.Tensor,
    depth: torch.Tensor,
    foreground: torch.Tensor,
    anchors: torch.Tensor,
    focal: float,
    background: BackgroundTarget | None = None,
) -> tuple[Refinement, torch.Tensor]:
    """Score one view's Ω and relabel it with the configured gates: (the refinement, C per pixel).

    `paper`: Algorithm 1 with `tau_conf`, τ_acc and δ. `adaptive`: the module docstring's rules; a pixel
    relabelled to background gets label K = len(anchors) (with `background` given and the part on)."""
    similarity, score = score_view(cfg, projected, labels, depth, foreground, anchors)
    gates = dict(tau_acc=cfg.tau_acc, gate1=cfg.gate1, gate2=cfg.gate2, gate3=cfg.gate3)
    if cfg.gates == "paper":
        return refine_labels(similarity, labels, score, tau_conf=tau_conf, margin=cfg.margin, **gates), score
    parts = adaptive_parts(cfg)
    vectors, extra = anchors, None
    if "background" in parts and background is not None:
        row = background.vector.reshape(1, -1).to(anchors)
        vectors = torch.cat([anchors, row])
        similarity = torch.cat([similarity, anchor_similarity(projected, row)], 1)
        extra = {len(anchors): background.own_similarity}
    gate1_score = relative_consistency(score, labels, vectors) if "relative-gate1" in parts else score
    margin = pair_margin(vectors, class_spread(similarity, labels, extra)) if "pair-margin" in parts else cfg.margin
    refinement = refine_labels(similarity, labels, gate1_score, tau_conf=tau_conf, margin=margin, **gates)
    if len(vectors) > len(anchors):
        refinement = _background_at_silhouettes(refinement, labels, depth, foreground, focal, cfg.silhouette_angle,
                                                len(anchors))
    return refinement, score


def _background_at_silhouettes(refinement: Refinement, labels: torch.Tensor, depth: torch.Tensor,
                               foreground: torch.Tensor, focal: float, angle: float, background: int) -> Refinement:
    """Keep a relabelling to background only where its connected region touches a depth silhouette."""
    to_background = (refinement.accepted & (refinement.labels == background)).cpu().numpy()
    if not to_background.any():
        return refinement
    height, width = depth.shape
    flat = foreground.cpu().numpy()
    selected = np.zeros(height * width, bool)
    selected[flat[to_background]] = True
    kept = touching(selected.reshape(height, width), silhouette(depth, focal, angle).cpu().numpy()).reshape(-1)[flat]
    dropped = torch.from_numpy(to_background & ~kept).to(labels.device)
    accepted = refinement.accepted & ~dropped
    refined = torch.where(dropped, labels.long(), refinement.labels)
    return Refinement(refined, refinement.candidates, accepted, accepted & (refined != labels.long()),
                      refinement.acceptance, refinement.clear_margin)
