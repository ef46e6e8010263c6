"""Geo-Semantic Feedback Loop (paper §GSFL, Algorithm 1): consistency score, three gates, anchor EMA.

Everything here works on the foreground pixels Ω of one training view, flattened to P rows:
`projected` (P, D) = φ(F) at those pixels, `labels` (P,) = the tracker's class at each pixel as an index
into the anchor table (K, D). Background pixels never enter: GSFL only relabels foreground pixels. The
paper's gates relabel only to another anchor; the adaptive gates (`gates adaptive`, below) may also relabel
to background, label K.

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
from typing import Any, NamedTuple

import numpy as np
import torch
import torch.nn.functional as F

from sadgs.config import GSFLConfig
from sadgs.semantic.truth import count_truth


# ---- schedule ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class GSFLSchedule:
    """When GSFL is active, the τ_conf ramp and the anchor EMA period, in semantic iterations (0-based steps).

    Steps 0 .. warmup−1 are the warm-up (M' = M_2D); from step `warmup` on GSFL refines. τ_conf equals
    `tau_start` at step `warmup`, rises linearly to `tau_end` at step `warmup + ramp`, then stays. The
    anchors are updated after every `anchor_every`-th active iteration.
    """

    warmup: int
    ramp: int
    tau_start: float
    tau_end: float
    iterations: int
    anchor_every: int

    @classmethod
    def from_config(cls, cfg: GSFLConfig, iterations: int) -> "GSFLSchedule":
        """Scale the paper's 5000/20000 warm-up, 10000/20000 ramp and 500/20000 Δ_anc to this run's iteration
        count (an absolute `anchor_every` overrides the last)."""
        period = cfg.anchor_every if cfg.anchor_every is not None else max(1, int(round(cfg.anchor_every_fraction * iterations)))
        return cls(
            warmup=int(round(cfg.warmup_fraction * iterations)),
            ramp=int(round(cfg.ramp_fraction * iterations)),
            tau_start=cfg.tau_conf_start,
            tau_end=cfg.tau_conf_end,
            iterations=iterations,
            anchor_every=period,
        )

    @property
    def anchor_updates(self) -> int:
        """How many EMA updates a run of `iterations` makes (the paper's schedule: (20000 − 5000) / 500 = 30)."""
        return max(self.iterations - self.warmup, 0) // self.anchor_every

    def active(self, step: int) -> bool:
        return step >= self.warmup

    def tau_conf(self, step: int) -> float:
        if self.ramp <= 0:
            return self.tau_end if step >= self.warmup else self.tau_start
        progress = min(max((step - self.warmup) / self.ramp, 0.0), 1.0)
        return self.tau_start + (self.tau_end - self.tau_start) * progress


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


# ---- adaptive gates ---------------------------------------------------------------------------------
ADAPTIVE_PARTS = ("relative-gate1", "pair-margin", "background")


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
    edge = depth_edge(depth, cfg.depth_term).reshape(-1)[foreground]
    similarity = anchor_similarity(projected, anchors)
    score = consistency_score(similarity, labels, edge, geometric_lambda(cfg))
    gates = dict(tau_acc=cfg.tau_acc, gate1=cfg.gate1, gate2=cfg.gate2, gate3=cfg.gate3)
    if cfg.gates == "paper":
        return refine_labels(similarity, labels, score, tau_conf=tau_conf, margin=cfg.margin, **gates), score
    parts = set(ADAPTIVE_PARTS) - set(cfg.adaptive_without)
    vectors, extra = anchors, None
    if "background" in parts and background is not None:
        vectors = torch.cat([anchors, background.vector.reshape(1, -1).to(anchors)])
        similarity = torch.cat([similarity, anchor_similarity(projected, background.vector.reshape(1, -1).to(anchors))], 1)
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


# ---- anchor EMA -------------------------------------------------------------------------------------
class AnchorEMA:
    """Tracked-mask-guided anchor update: a_k ← norm(m·a_k + (1−m)·norm(mean φ(F) over P_k)).

    P_k is the set of pixels that the *tracker's* mask M_2D (not the refined M') gives to k, taken over
    every view rendered since the previous update (Δ_anc views with one view per iteration): the sums
    are accumulated per iteration and cleared by `apply`. This uses the features the loop computes
    anyway (no extra renders) and averages over Δ_anc viewpoints rather than a fixed sample. An anchor
    whose track had no pixel in those views keeps its value. No gradient flows (inputs are detached).

    The (K, D) sums and K counts live on the anchors' device, so φ(F) never leaves it; the sums are float64
    (a pixel's share of a sum over Δ_anc views of a million pixels each is below float32's resolution).
    """

    def __init__(self, n_anchors: int, dim: int, device: torch.device | str = "cpu") -> None:
        self.sums = torch.zeros(n_anchors, dim, dtype=torch.float64, device=device)
        self.counts = torch.zeros(n_anchors, dtype=torch.int64, device=device)

    @torch.no_grad()
    def accumulate(self, projected: torch.Tensor, labels: torch.Tensor) -> None:
        labels = labels.long().to(self.sums.device)
        self.sums.index_add_(0, labels, projected.detach().to(device=self.sums.device, dtype=torch.float64))
        self.counts += torch.bincount(labels, minlength=self.counts.numel())

    @torch.no_grad()
    def apply(self, anchors: torch.Tensor, momentum: float) -> torch.Tensor:
        """The updated (K, D) anchors (same dtype/device as `anchors`); clears the accumulators."""
        seen = (self.counts > 0).to(anchors.device)
        mean = F.normalize(self.sums / self.counts.clamp_min(1).unsqueeze(1).to(torch.float64), dim=-1).to(anchors.device)
        new = F.normalize(momentum * anchors.detach().to(torch.float64) + (1.0 - momentum) * mean, dim=-1)
        updated = torch.where(seen.unsqueeze(1), new.to(anchors.dtype), anchors.detach())
        self.sums.zero_()
        self.counts.zero_()
        return updated

    def state_dict(self) -> dict[str, torch.Tensor]:
        """The sums and counts on the host (a checkpoint loads on any device)."""
        return {"sums": self.sums.cpu().clone(), "counts": self.counts.cpu().clone()}

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        self.sums = state["sums"].to(device=self.sums.device, dtype=torch.float64).clone()
        self.counts = state["counts"].to(device=self.counts.device, dtype=torch.int64).clone()


# ---- the loop as one object -------------------------------------------------------------------------
@dataclass
class ViewFeedback:
    """What GSFL returns for one training view: the mask the loss uses, its targets and the diagnostics."""

    labels: torch.Tensor
    """(P,) M' (the tracker's labels during warm-up); K where the adaptive gates relabelled to background."""
    targets: torch.Tensor
    """(P, D) the anchors of M' as they were when the view was scored (before any EMA update it triggered)."""
    kept: torch.Tensor
    """(P,) bool: the pixels L_sad covers (all but those relabelled to background in a run without a target)."""
    mean_consistency: float
    update_rate: float
    tau_conf: float
    active: bool
    refinement: Refinement | None


class GSFLRow(NamedTuple):
    """One training iteration of `GeoSemanticFeedback.rows` (gsfl.csv's row)."""

    step: int
    view: int
    active: int
    tau_conf: float
    mean_consistency: float
    update_rate: float
    fixed: int | str
    """Ground-truth counts of the relabelling ("" where the scene has no ground truth)."""
    broken: int | str


DIAGNOSTIC_COLUMNS = GSFLRow._fields


class GeoSemanticFeedback:
    """The Geo-Semantic Feedback Loop beside the semantic trainer, which calls it once per training view.

    It owns the schedule (warm-up, τ_conf ramp), the geometric term, the three gates, the anchors and their
    tracked-mask EMA with its Δ_anc timing, the per-iteration diagnostics and their ground-truth counts (when
    the scene has ground truth), and its checkpoint state. The EMA accumulates the tracker's pixels of every
    active iteration and updates the anchors after every Δ_anc-th active iteration (the first after
    iteration warmup + Δ_anc − 1), once the view's targets have been taken.
    """

    def __init__(
        self, cfg: GSFLConfig, iterations: int, anchors: torch.Tensor, instance_of_label: np.ndarray | None = None,
        background_target: torch.Tensor | None = None,
    ) -> None:
        self.cfg = cfg
        self.schedule = GSFLSchedule.from_config(cfg, iterations)
        self.anchors = anchors.detach().clone()
        self.ema = AnchorEMA(anchors.shape[0], anchors.shape[1], anchors.device)
        self.instance_of_label = instance_of_label
        self.background_target = background_target
        self.rows: list[GSFLRow] = []

    @property
    def depth_lambda(self) -> float:
        """λ of the configured geometric term."""
        return geometric_lambda(self.cfg)

    @property
    def wants_background(self) -> bool:
        """Whether `refine` can use the view's background (adaptive gates with the background part on)."""
        return self.cfg.gates == "adaptive" and "background" not in self.cfg.adaptive_without

    def background(self, projected_background: torch.Tensor | None) -> BackgroundTarget | None:
        """The view's background target: the preset's background target where there is one, else the normalised
        mean of φ(F) over the sampled tracker-background pixels `projected_background` (S, D)."""
        if not self.wants_background or projected_background is None or projected_background.shape[0] == 0:
            return None
        vector = self.background_target if self.background_target is not None else \
            F.normalize(projected_background.mean(dim=0), dim=0, eps=1e-8)
        return BackgroundTarget(vector, anchor_similarity(projected_background, vector.reshape(1, -1))[:, 0])

    def targets_of(self, labels: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(targets (P, D), kept (P,) bool): each label's anchor, or the background target for label K; a pixel
        relabelled to background leaves Ω (kept False) where the run has no background target."""
        n = self.anchors.shape[0]
        background = labels >= n
        targets = self.anchors[labels.clamp_max(n - 1)]
        if self.background_target is not None:
            targets = torch.where(background.unsqueeze(1), self.background_target.to(targets), targets)
            return targets, torch.ones_like(background)
        return targets, ~background

    @torch.no_grad()
    def refine(self, projected: torch.Tensor, labels: torch.Tensor, depth: torch.Tensor, foreground: torch.Tensor,
               step: int, focal: float = 1.0, projected_background: torch.Tensor | None = None) -> ViewFeedback:
        """Score one view's foreground pixels Ω (flat indices `foreground` into the H×W `depth`) and, once active,
        refine the tracker's `labels` with the configured gates (`focal`, in pixels, and the background pixels'
        features `projected_background` serve the adaptive background target). Changes no state.

        The score is computed in warm-up too, so the convergence figure shows its trend before activation;
        each call starts again from the tracker's labels (no relabelling is carried over)."""
        tau = self.schedule.tau_conf(step)
        active = self.schedule.active(step)
        if labels.numel() == 0:
            empty = self.anchors[labels.long()]
            return ViewFeedback(labels, empty, torch.ones_like(labels, dtype=torch.bool), float("nan"), 0.0, tau,
                                active, None)
        if not active:
            edge = depth_edge(depth, self.cfg.depth_term).reshape(-1)[foreground]
            score = consistency_score(anchor_similarity(projected.detach(), self.anchors), labels, edge, self.depth_lambda)
            return ViewFeedback(labels, self.anchors[labels.long()], torch.ones_like(labels, dtype=torch.bool),
                                float(score.mean()), 0.0, tau, False, None)
        refinement, score = relabel_view(self.cfg, tau, projected.detach(), labels, depth, foreground, self.anchors,
                                         focal, self.background(projected_background))
        targets, kept = self.targets_of(refinement.labels)
        return ViewFeedback(refinement.labels, targets, kept, float(score.mean()), refinement.update_rate, tau, True,
                            refinement)

    @torch.no_grad()
    def __call__(self, step: int, view: int, projected: torch.Tensor, labels: torch.Tensor, depth: torch.Tensor,
                 foreground: torch.Tensor, true_ids: np.ndarray | None = None, focal: float = 1.0,
                 projected_background: torch.Tensor | None = None) -> ViewFeedback:
        """One training iteration's GSFL: refine, log the diagnostics row, feed the EMA, update the anchors when due."""
        result = self.refine(projected, labels, depth, foreground, step, focal, projected_background)
        fixed: int | str = ""
        broken: int | str = ""
        if self.instance_of_label is not None and true_ids is not None and result.refinement is not None:
            counts = count_truth(labels.cpu().numpy(), result.labels.cpu().numpy(), true_ids, self.instance_of_label)
            fixed, broken = counts.fixed, counts.broken
        self.rows.append(GSFLRow(step, view, int(result.active), result.tau_conf, result.mean_consistency,
                                 result.update_rate, fixed, broken))
        if result.active and self.cfg.anchor_ema:
            self.ema.accumulate(projected.detach(), labels)  # the tracked mask, not M'
            if self.anchor_update_due(step):
                self.anchors = self.ema.apply(self.anchors, self.cfg.anchor_momentum)
        return result

    def anchor_update_due(self, step: int) -> bool:
        """Whether the anchors are updated at the end of iteration `step`: after every Δ_anc-th active iteration."""
        done = step + 1 - self.schedule.warmup
        return self.cfg.anchor_ema and done > 0 and done % self.schedule.anchor_every == 0

    @property
    def anchor_updates(self) -> int:
        """The number of anchor EMA updates this run makes (0 with the EMA off)."""
        return self.schedule.anchor_updates if self.cfg.anchor_ema else 0

    def state_dict(self) -> dict[str, Any]:
        """Everything that changes while training: the anchors, the EMA's sums and the diagnostics rows."""
        return {"anchors": self.anchors.detach().cpu().clone(), "ema": self.ema.state_dict(), "rows": [tuple(r) for r in self.rows]}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if tuple(state["anchors"].shape) != tuple(self.anchors.shape):
            raise ValueError(f"GSFL state has {tuple(state['anchors'].shape)} anchors, this run {tuple(self.anchors.shape)}")
        self.anchors = state["anchors"].to(dtype=self.anchors.dtype, device=self.anchors.device).clone()
        self.ema.load_state_dict(state["ema"])
        self.rows = [GSFLRow(*r) for r in state["rows"]]
