"""The differentiable Gaussian rasterizer: one function, `rasterize`, with three backends.

`torch` (pure PyTorch, the reference), `cpu` (native C++/OpenMP, compiled on first use) and `gsplat` (CUDA).
All follow gsplat 1.5.3's classic 3DGS semantics and return gsplat-style `meta`, so one densification
strategy serves every backend. Every other stage renders through `rasterize` or `render_gaussians`.
"""

from __future__ import annotations

from .determinism import deterministic, set_deterministic
from .pipeline import BACKENDS, RenderOutput, camera_centres, camera_tensors, rasterize, render_gaussians, resolve_backend
from .projection import LOWPASS_EPS2D

__all__ = [
    "BACKENDS", "LOWPASS_EPS2D", "RenderOutput", "camera_centres", "camera_tensors", "deterministic", "rasterize",
    "render_gaussians", "resolve_backend", "set_deterministic",
]
