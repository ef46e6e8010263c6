"""Geo-Semantic Feedback Loop (paper §GSFL, Algorithm 1): consistency score, three gates, anchor EMA.

Everything here works on the foreground pixels Ω of one training view, flattened to P rows:
`projected` (P, D) = φ(F) at those pixels, `labels` (P,) = the tracker's class at each pixel as an index
into the anchor table (K, D). Background pixels never enter: GSFL only relabels foreground pixels, and
only to another anchor, never to background.

Depth gradient (the geometric term's |∇D|): `torch.gradient` on the rendered expected depth with unit
pixel spacing, i.e. central differences (D[i+1] − D[i−1]) / 2 inside the image and one-sided first
differences (D[1] − D[0], D[-1] − D[-2]) on the border rows/columns; |∇D| = sqrt(dx² + dy²) in scene
units per pixel (an image one pixel wide or high has a zero derivative along that axis). The depth is
the rasterizer's Σw·z/Σw, so it is in the scene's own units.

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
    margin: float,
    gate1: bool = True,
    gate2: bool = True,
    gate3: bool = True,
) -> Refinement:
    """Algorithm 1, vectorised: M' starts as the tracker's labels; a pixel takes k* = argmax_k s_k when
    (Gate 1) C < τ_conf, (Gate 2) s_k* ≥ τ_acc and (Gate 3) s_k* − s_(2) ≥ δ. A disabled gate passes
    every pixel. With a single anchor there is no runner-up, so Gate 3 passes (s_(2) = −∞)."""
    labels = labels.long()
    n_pixels, n_anchors = similarity.shape
    if n_anchors >= 2:
        top2 = similarity.topk(2, dim=1)
        best, second = top2.values[:, 0], top2.values[:, 1]
        k_star = top2.indices[:, 0]
    else:
        best = similarity[:, 0]
        second = torch.full_like(best, float("-inf"))
        k_star = torch.zeros(n_pixels, dtype=torch.long, device=similarity.device)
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
    """(P,) M' (the tracker's labels during warm-up)."""
    targets: torch.Tensor
    """(P, D) the anchors of M' as they were when the view was scored (before any EMA update it triggered)."""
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
        self, cfg: GSFLConfig, iterations: int, anchors: torch.Tensor, instance_of_label: np.ndarray | None = None
    ) -> None:
        self.cfg = cfg
        self.schedule = GSFLSchedule.from_config(cfg, iterations)
        self.anchors = anchors.detach().clone()
        self.ema = AnchorEMA(anchors.shape[0], anchors.shape[1], anchors.device)
        self.instance_of_label = instance_of_label
        self.rows: list[GSFLRow] = []

    @property
    def depth_lambda(self) -> float:
        """λ of the configured geometric term."""
        return geometric_lambda(self.cfg)

    @torch.no_grad()
    def refine(self, projected: torch.Tensor, labels: torch.Tensor, depth: torch.Tensor, foreground: torch.Tensor,
               step: int) -> ViewFeedback:
        """Score one view's foreground pixels Ω (flat indices `foreground` into the H×W `depth`) and, once active,
        refine the tracker's `labels` with the enabled gates. Changes no state.

        The score is computed in warm-up too, so the convergence figure shows its trend before activation;
        each call starts again from the tracker's labels (no relabelling is carried over)."""
        tau = self.schedule.tau_conf(step)
        active = self.schedule.active(step)
        if labels.numel() == 0:
            empty = self.anchors[labels.long()]
            return ViewFeedback(labels, empty, float("nan"), 0.0, tau, active, None)
        edge = depth_edge(depth, self.cfg.depth_term).reshape(-1)[foreground]
        similarity = anchor_similarity(projected.detach(), self.anchors)
        score = consistency_score(similarity, labels, edge, self.depth_lambda)
        if not active:
            return ViewFeedback(labels, self.anchors[labels.long()], float(score.mean()), 0.0, tau, False, None)
        cfg = self.cfg
        refinement = refine_labels(similarity, labels, score, tau_conf=tau, tau_acc=cfg.tau_acc, margin=cfg.margin,
                                   gate1=cfg.gate1, gate2=cfg.gate2, gate3=cfg.gate3)
        return ViewFeedback(refinement.labels, self.anchors[refinement.labels], float(score.mean()),
                            refinement.update_rate, tau, True, refinement)

    @torch.no_grad()
    def __call__(self, step: int, view: int, projected: torch.Tensor, labels: torch.Tensor, depth: torch.Tensor,
                 foreground: torch.Tensor, true_ids: np.ndarray | None = None) -> ViewFeedback:
        """One training iteration's GSFL: refine, log the diagnostics row, feed the EMA, update the anchors when due."""
        result = self.refine(projected, labels, depth, foreground, step)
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
