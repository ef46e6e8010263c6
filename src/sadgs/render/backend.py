"""The two stages a `torch` or `cpu` backend implements, with one signature each, so `rasterize` calls either
without knowing which (gsplat runs the whole pipeline in one call and is not one of these)."""

from __future__ import annotations

from typing import NamedTuple, Protocol

import torch

from .projection import Projection


class Composite(NamedTuple):
    """Blended values of one compositing pass, no background."""

    colors: torch.Tensor
    """(C, H, W, D) Σ w·value."""
    depth_sum: torch.Tensor
    """(C, H, W, 1) Σ w·z (the expected depth once divided by alpha)."""
    alpha: torch.Tensor
    """(C, H, W, 1) Σ w."""


class Backend(Protocol):
    """A module with `project` and `composite` (`torch_backend`, `cpu_backend`)."""

    def project(self, means: torch.Tensor, quats: torch.Tensor, scales: torch.Tensor, opacities: torch.Tensor,
                viewmats: torch.Tensor, Ks: torch.Tensor, width: int, height: int, near_plane: float,
                far_plane: float, eps2d: float) -> Projection:
        """EWA projection of N Gaussians into C cameras (`projection.project`'s contract)."""
        ...

    def composite(self, means2d: torch.Tensor, conics: torch.Tensor, opacities: torch.Tensor, values: torch.Tensor,
                  radii: torch.Tensor, depths: torch.Tensor, width: int, height: int) -> Composite:
        """Front-to-back blending of (C, N, ·) inputs in depth order; the depths are blended too."""
        ...
