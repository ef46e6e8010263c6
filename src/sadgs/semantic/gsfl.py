"""Geo-Semantic Feedback Loop (paper §GSFL, Algorithm 1) beside the distilled field's trainer: the schedule
(warm-up, τ_conf ramp), the anchor EMA and the loop object with its diagnostics and checkpoint state. The
per-view operations (consistency score, gates, adaptive gates) are `semantic.gates`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
import torch
import torch.nn.functional as F

from sadgs.config import GSFLConfig
from sadgs.semantic.gates import (
    BackgroundTarget,
    Refinement,
    adaptive_parts,
    anchor_similarity,
    relabel_view,
    score_view,
)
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
    def wants_background(self) -> bool:
        """Whether `refine` can use the view's background (adaptive gates with the background part on)."""
        return "background" in adaptive_parts(self.cfg)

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
            _, score = score_view(self.cfg, projected.detach(), labels, depth, foreground, self.anchors)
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
