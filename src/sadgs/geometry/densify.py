"""Adaptive density control: gsplat's `DefaultStrategy` (the 3DGS rules) with a cap and a working reset.

gsplat's strategy runs on CPU tensors as long as `info` carries `means2d` (with its gradient), `radii`,
`width`, `height`, `n_cameras` and `gaussian_ids`, which our rasterizer's `meta` does. Two additions:
- a cap on the number of Gaussians (`max_gaussians`): when more candidates pass the gradient threshold than
  there is room for, only those with the largest mean screen-space gradient grow;
- the periodic opacity reset, which gsplat 1.5.3 never performs (`step % reset_every == 0 & step > 0`
  parses as a chained comparison that is always false); `reset_opacity_due` says when to do it instead.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from gsplat.strategy import DefaultStrategy
from gsplat.strategy.ops import reset_opa

from sadgs.config import DensifyConfig


@dataclass
class CappedDefaultStrategy(DefaultStrategy):
    """DefaultStrategy that never grows past `max_gaussians` (each duplicate or split adds one Gaussian)."""

    max_gaussians: int = 3_000_000

    @torch.no_grad()
    def _grow_gs(self, params: Any, optimizers: Any, state: dict[str, Any], step: int) -> tuple[int, int]:
        room = self.max_gaussians - len(params["means"])
        mean_grad = state["grad2d"] / state["count"].clamp_min(1)
        candidates = mean_grad > self.grow_grad2d
        if int(candidates.sum()) > max(room, 0):
            keep = torch.zeros_like(candidates)
            if room > 0:
                keep[torch.topk(torch.where(candidates, mean_grad, -1.0), room).indices] = True
            state["grad2d"] = torch.where(keep, state["grad2d"], torch.zeros_like(state["grad2d"]))
        return super()._grow_gs(params, optimizers, state, step)


def make_strategy(cfg: DensifyConfig) -> CappedDefaultStrategy:
    return CappedDefaultStrategy(
        prune_opa=cfg.prune_opa,
        grow_grad2d=cfg.grow_grad2d,
        grow_scale3d=cfg.grow_scale3d,
        grow_scale2d=cfg.grow_scale2d,
        prune_scale3d=cfg.prune_scale3d,
        prune_scale2d=cfg.prune_scale2d,
        refine_start_iter=cfg.refine_start_iter,
        refine_stop_iter=cfg.refine_stop_iter,
        refine_every=cfg.refine_every,
        reset_every=cfg.reset_every,
        max_gaussians=cfg.max_gaussians,
    )


def reset_opacity_due(cfg: DensifyConfig, step: int) -> bool:
    """The reset upstream intends: every `reset_every` steps, inside the refinement window."""
    return step > 0 and step % cfg.reset_every == 0 and step < cfg.refine_stop_iter


def reset_opacity(params: Any, optimizers: Any, state: dict[str, Any], cfg: DensifyConfig) -> None:
    """Clamp every opacity to 2·prune_opa and clear its Adam moments (gsplat's `reset_opa`)."""
    reset_opa(params, optimizers, state, value=2.0 * cfg.prune_opa)
