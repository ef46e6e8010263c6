"""`gsplat.rasterization` on CUDA with our conventions (imported lazily: gsplat is an optional extra)."""

from __future__ import annotations

import functools
from typing import Any, Optional

import torch

from ..errors import SadgsError


@functools.lru_cache(maxsize=1)
def available() -> bool:
    """Whether gsplat imports (it does without a GPU; its CUDA kernels compile on first CUDA use)."""
    try:
        import gsplat  # noqa: F401
    except Exception:
        return False
    return True


def gsplat_kwargs(
    means: torch.Tensor,
    quats: torch.Tensor,
    scales: torch.Tensor,
    opacities: torch.Tensor,
    values: torch.Tensor,
    viewmats: torch.Tensor,
    Ks: torch.Tensor,
    width: int,
    height: int,
    *,
    sh_degree: Optional[int],
    backgrounds: Optional[torch.Tensor],
    near_plane: float,
    far_plane: float,
    eps2d: float,
) -> dict[str, Any]:
    """Keyword arguments of `gsplat.rasterization` that reproduce `sadgs.render.rasterize`.

    Expected depth comes from render_mode "RGB+ED" (depth as the last channel, divided by alpha); the unpacked
    layout keeps `meta` in the (C, N, ·) shapes the other backends return; "classic" is 3DGS's blending.
    """
    return dict(
        means=means,
        quats=quats,
        scales=scales,
        opacities=opacities,
        colors=values,
        viewmats=viewmats,
        Ks=Ks,
        width=int(width),
        height=int(height),
        near_plane=float(near_plane),
        far_plane=float(far_plane),
        eps2d=float(eps2d),
        sh_degree=sh_degree,
        backgrounds=backgrounds,
        packed=False,
        tile_size=16,
        render_mode="RGB+ED",
        rasterize_mode="classic",
        camera_model="pinhole",
        absgrad=False,
        sparse_grad=False,
    )


def split_outputs(
    render_colors: torch.Tensor, render_alphas: torch.Tensor, gsplat_meta: dict[str, Any]
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, dict[str, Any]]:
    """(colors, depth, alpha, meta) from gsplat's outputs: depth is the last channel of "RGB+ED"."""
    meta = {
        "means2d": gsplat_meta["means2d"],
        "radii": gsplat_meta["radii"],
        "depths": gsplat_meta["depths"],
        "conics": gsplat_meta["conics"],
        "width": gsplat_meta["width"],
        "height": gsplat_meta["height"],
        "tile_size": gsplat_meta["tile_size"],
        "n_cameras": gsplat_meta["n_cameras"],
        "gaussian_ids": None,
        "backend": "gsplat",
    }
    return render_colors[..., :-1], render_colors[..., -1:], render_alphas, meta


def rasterize(**kwargs: Any) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, dict[str, Any]]:
    """Run gsplat with `gsplat_kwargs(...)` and return (colors, depth, alpha, meta)."""
    if not available():
        raise SadgsError("backend 'gsplat': gsplat is not installed (pip install 'sadgs[cuda]', or use backend 'cpu')")
    if not kwargs["means"].is_cuda:
        raise SadgsError("backend 'gsplat' needs CUDA tensors (use backend 'auto', 'cpu' or 'torch' on the CPU)")
    if kwargs["means"].dtype != torch.float32:
        raise SadgsError("backend 'gsplat' supports float32 only (use backend 'torch' for float64)")
    import gsplat

    render_colors, render_alphas, gsplat_meta = gsplat.rasterization(**kwargs)
    return split_outputs(render_colors, render_alphas, gsplat_meta)
