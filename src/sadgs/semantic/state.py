"""The distilled field's training state: one iteration of the semantic training loop (paper §SAD, §GSFL, Eq. L_total = L_sad(M')) and its checkpoint.

Geometry is frozen. Each iteration renders one training view's feature map F and expected depth D, applies φ
at the foreground pixels Ω only (the only pixels the loss and GSFL read), lets GSFL (`GeoSemanticFeedback`,
called once per view) turn the tracker's mask M_2D into M' and give its anchors as targets, and steps Adam on
{f_i} and φ. Anchors change only through GSFL's tracked-mask EMA (no gradient); without GSFL they stay the
consensus anchors. The per-view baseline uses its own targets and no GSFL.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch

from sadgs.config import SemanticConfig, to_dict
from sadgs.errors import input_error
from sadgs.io import atomic_path
from sadgs.semantic.data import SemanticData
from sadgs.semantic.gsfl import GeoSemanticFeedback
from sadgs.semantic.head import ProjectionHead
from sadgs.semantic.loss import sad_loss

CHECKPOINT_VERSION = 2


class LossRow(NamedTuple):
    """One training iteration of `TrainingState.loss_rows` (loss.csv's row)."""

    step: int
    view: int
    loss: float


class TrainingState:
    """Everything that changes while training, and its checkpoint (features, φ, Adam, GSFL's state, step, view
    order and RNG, the loss rows), so that `--resume` continues exactly."""

    def __init__(self, data: SemanticData, scfg: SemanticConfig, gsfl_on: bool) -> None:
        self.data = data
        self.scfg = scfg
        n = len(data.gaussians)
        generator = torch.Generator().manual_seed(scfg.seed)
        torch.manual_seed(scfg.seed)
        self.features = torch.nn.Parameter(
            (torch.randn(n, scfg.feature_dim, generator=generator) * scfg.init_feature_std).to(data.device)
        )
        self.head = ProjectionHead(scfg.feature_dim, scfg.hidden_dim, data.anchor_dim).to(data.device)
        self.optimizer = torch.optim.Adam(
            [
                {"params": [self.features], "lr": scfg.lr_features, "name": "features"},
                {"params": list(self.head.parameters()), "lr": scfg.lr_head, "name": "head"},
            ]
        )
        self.feedback = (
            GeoSemanticFeedback(scfg.gsfl, scfg.iterations, data.initial_anchors, data.instance_of_label,
                                data.background_target) if gsfl_on else None
        )
        self.rng = np.random.default_rng(scfg.seed)
        self.order: list[int] = []
        self.step = 0
        self.loss_rows: list[LossRow] = []
        self.train_seconds = 0.0

    @property
    def anchors(self) -> torch.Tensor:
        """The anchors as they are now: GSFL's (EMA-updated) ones, else the consensus anchors."""
        return self.feedback.anchors if self.feedback is not None else self.data.initial_anchors

    def next_view(self) -> int:
        """One view per iteration, each epoch a fresh random permutation of the training views."""
        if not self.order:
            self.order = [int(i) for i in self.rng.permutation(len(self.data.views))]
        return self.order.pop()

    def iteration(self) -> None:
        """Iteration `step`: render a view's features and depth, φ at its foreground, GSFL's targets, one Adam
        step on {f_i} and φ."""
        data, scfg = self.data, self.scfg
        view_index = self.next_view()
        view = data.views[view_index]
        rendered, depth = data.render(view, self.features)
        projected = self.head(rendered[view.foreground])
        projected_bg = self.sampled_background(view, rendered)
        if self.feedback is not None:
            feedback = self.feedback(self.step, view_index, projected, view.labels, depth, view.foreground,
                                     view.true_ids, view.focal, projected_bg)
            projected, targets = projected[feedback.kept], feedback.targets[feedback.kept]
        elif data.per_view_targets is not None:
            targets = data.per_view_targets[view_index][view.labels]
        else:
            targets = data.initial_anchors[view.labels]
        loss = sad_loss(projected, targets)
        if data.background_target is not None and projected_bg is not None:
            loss = loss + scfg.background_weight * sad_loss(projected_bg, data.background_target.expand_as(projected_bg))
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        self.loss_rows.append(LossRow(self.step, view_index, float(loss.detach())))
        self.step += 1

    def sampled_background(self, view, rendered: torch.Tensor) -> torch.Tensor | None:
        """φ(F) at `background_samples` of the view's tracker-background pixels, drawn uniformly with replacement
        (an unbiased mean at a fixed cost): the background term's pixels (with gradient) and the adaptive gates'
        background statistic. None when neither is on or the view has no background pixel."""
        for_loss = self.data.background_target is not None
        for_gates = self.feedback is not None and self.feedback.wants_background
        if not (for_loss or for_gates) or not view.background.numel():
            return None
        pick = torch.randint(view.background.numel(), (self.scfg.background_samples,), device=self.data.device)
        with torch.set_grad_enabled(for_loss and torch.is_grad_enabled()):
            return self.head(rendered[view.background[pick]])

    def postfix(self) -> dict[str, str]:
        shown = {"loss": f"{self.loss_rows[-1].loss:.4f}"}
        if self.feedback is not None and self.feedback.rows:
            row = self.feedback.rows[-1]
            shown.update(C=f"{row.mean_consistency:.3f}", upd=f"{row.update_rate:.4f}")
        return shown

    def save_checkpoint(self, path: Path) -> None:
        state = {
            "version": CHECKPOINT_VERSION,
            "semantic": to_dict(self.scfg),
            "track_ids": self.data.track_ids,
            "n_gaussians": len(self.data.gaussians),
            "step": self.step,
            "features": self.features.detach().cpu(),
            "head": {k: v.cpu() for k, v in self.head.state_dict().items()},
            "optimizer": self.optimizer.state_dict(),
            "gsfl": self.feedback.state_dict() if self.feedback is not None else None,
            "rng": self.rng.bit_generator.state,
            "torch_rng": torch.get_rng_state(),
            "order": list(self.order),
            "loss_rows": [tuple(r) for r in self.loss_rows],
            "train_seconds": self.train_seconds,
        }
        with atomic_path(path) as tmp:
            torch.save(state, tmp)

    def restore(self, saved: dict[str, Any], path: Path) -> None:
        data = self.data
        if saved["n_gaussians"] != len(data.gaussians) or saved["track_ids"] != data.track_ids:
            raise input_error(path, "checkpoint was made from other geometry or priors", "rerun without --resume")
        with torch.no_grad():
            self.features.copy_(saved["features"].to(data.device))
        self.head.load_state_dict(saved["head"])
        self.optimizer.load_state_dict(saved["optimizer"])
        if self.feedback is not None:
            self.feedback.load_state_dict(saved["gsfl"])
        self.rng.bit_generator.state = saved["rng"]
        torch.set_rng_state(saved["torch_rng"])
        self.order = list(saved["order"])
        self.step = int(saved["step"])
        self.loss_rows = [LossRow(*r) for r in saved["loss_rows"]]
        self.train_seconds = float(saved["train_seconds"])


def read_checkpoint(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise input_error(path, "no checkpoint to resume from", "run without --resume to start afresh")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for a damaged file
        raise input_error(path, f"corrupt checkpoint ({type(exc).__name__})", "delete it and rerun without --resume") from None
    if not isinstance(data, dict) or data.get("version") != CHECKPOINT_VERSION:
        raise input_error(path, "not a semantic checkpoint of this version", "delete it and rerun without --resume")
    return data
