"""`rasterize`: projection, colour and compositing through one backend, with gsplat-style `meta`.

The `torch` and `cpu` backends implement the same two stages (`backend.Backend`), so this module runs either
the same way; gsplat does the whole pipeline in one CUDA call.
"""

from __future__ import annotations

from typing import Any, Literal, NamedTuple, Optional, Sequence, Union

import numpy as np
import torch

from ..errors import SadgsError
from . import cpu_backend, gsplat_backend, torch_backend
from .backend import Backend
from .projection import LOWPASS_EPS2D
from .sh import sh_to_color

BACKENDS = ("auto", "torch", "cpu", "gsplat")
BackgroundLike = Union[None, float, Sequence[float], np.ndarray, torch.Tensor]


class RenderOutput(NamedTuple):
    colors: torch.Tensor
    """(C, H, W, D) rendered values with the background composited as + bg·(1 − alpha)."""
    depth: torch.Tensor
    """(C, H, W, 1) expected camera-space depth Σ w·z / max(Σ w, 1e-10)."""
    alpha: torch.Tensor
    """(C, H, W, 1) accumulated opacity Σ w."""
    meta: dict[str, Any]
    """gsplat-style: means2d (C,N,2; call .retain_grad() to read its gradient), radii (C,N,2) int32, depths,
    conics, width, height, tile_size, n_cameras, gaussian_ids (None), backend (the one that ran)."""


def resolve_backend(backend: str, device: torch.device, dtype: torch.dtype) -> str:
    """The backend that will run: 'auto' is gsplat on CUDA float32 when it imports, else cpu if it builds, else torch."""
    if backend not in BACKENDS:
        raise SadgsError(f"unknown rasterizer backend {backend!r} (choose one of {', '.join(BACKENDS)})")
    if backend == "auto":
        if device.type == "cuda" and dtype == torch.float32 and gsplat_backend.available():
            return "gsplat"
        if device.type == "cpu" and cpu_backend.available():
            return "cpu"
        return "torch"
    if backend == "cpu":
        if device.type != "cpu":
            raise SadgsError(f"backend 'cpu' needs CPU tensors, got {device} (use backend 'auto' or 'torch')")
        if not cpu_backend.available():
            return "torch"  # the build failure was already reported as a warning
    return backend


def _check_shapes(
    means: torch.Tensor,
    quats: torch.Tensor,
    scales: torch.Tensor,
    opacities: torch.Tensor,
    values: torch.Tensor,
    viewmats: torch.Tensor,
    Ks: torch.Tensor,
    width: int,
    height: int,
    sh_degree: Optional[int],
    backgrounds: Optional[torch.Tensor],
) -> int:
    """Raise ValueError on inconsistent shapes; return the number of output channels."""
    n = means.shape[0] if means.ndim == 2 else -1
    expected = {"means": (means, (n, 3)), "quats": (quats, (n, 4)), "scales": (scales, (n, 3)), "opacities": (opacities, (n,))}
    for name, (tensor, shape) in expected.items():
        if tuple(tensor.shape) != shape:
            raise ValueError(f"rasterize: {name} has shape {tuple(tensor.shape)}, expected {shape}")
    if viewmats.ndim != 3 or tuple(viewmats.shape[1:]) != (4, 4):
        raise ValueError(f"rasterize: viewmats has shape {tuple(viewmats.shape)}, expected (C, 4, 4)")
    n_cameras = viewmats.shape[0]
    if tuple(Ks.shape) != (n_cameras, 3, 3):
        raise ValueError(f"rasterize: Ks has shape {tuple(Ks.shape)}, expected ({n_cameras}, 3, 3)")
    if int(width) < 1 or int(height) < 1:
        raise ValueError(f"rasterize: image size {width}x{height} must be at least 1x1")
    if sh_degree is None:
        if values.ndim not in (2, 3) or values.shape[-2] != n or (values.ndim == 3 and values.shape[0] != n_cameras):
            raise ValueError(f"rasterize: values has shape {tuple(values.shape)}, expected ({n}, D) or ({n_cameras}, {n}, D)")
        channels = values.shape[-1]
    else:
        if values.ndim not in (3, 4) or values.shape[-1] != 3 or values.shape[-3] != n:
            raise ValueError(f"rasterize: SH values have shape {tuple(values.shape)}, expected ({n}, K, 3)")
        channels = 3
    if backgrounds is not None and tuple(backgrounds.shape) != (n_cameras, channels):
        raise ValueError(f"rasterize: backgrounds has shape {tuple(backgrounds.shape)}, expected ({n_cameras}, {channels})")
    return channels


def camera_centres(viewmats: torch.Tensor) -> torch.Tensor:
    """(C, 3) world positions of the cameras: −Rᵀt."""
    rot = viewmats[:, :3, :3]
    return -torch.einsum("cji,cj->ci", rot, viewmats[:, :3, 3])


def rasterize(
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
    sh_degree: Optional[int] = None,
    backgrounds: Optional[torch.Tensor] = None,
    near_plane: float = 0.01,
    far_plane: float = 1e10,
    eps2d: float = LOWPASS_EPS2D,
    backend: str = "auto",
) -> RenderOutput:
    """Render N Gaussians into C pinhole cameras; differentiable w.r.t. means, quats, scales, opacities, values.

    means (N,3), quats (N,4) wxyz, scales (N,3) post-exp, opacities (N,) post-sigmoid in [0, 1]; values (N,D) or
    (C,N,D) features when `sh_degree` is None, else SH coefficients (N,K,3) or (C,N,K,3); viewmats (C,4,4)
    world→camera (OpenCV axes); Ks (C,3,3); backgrounds (C,D).
    """
    width, height = int(width), int(height)
    _check_shapes(means, quats, scales, opacities, values, viewmats, Ks, width, height, sh_degree, backgrounds)
    chosen = resolve_backend(backend, means.device, means.dtype)
    n_cameras, n_gaussians = viewmats.shape[0], means.shape[0]
    if chosen == "gsplat" and n_gaussians > 0:
        kwargs = gsplat_backend.gsplat_kwargs(
            means, quats, scales, opacities, values, viewmats, Ks, width, height, sh_degree=sh_degree,
            backgrounds=backgrounds, near_plane=near_plane, far_plane=far_plane, eps2d=eps2d,
        )
        return RenderOutput(*gsplat_backend.rasterize(**kwargs))
    if chosen == "gsplat":
        chosen = "torch"  # nothing to draw; gsplat's kernels are not needed for the background

    stages: Backend = cpu_backend if chosen == "cpu" else torch_backend
    proj = stages.project(means, quats, scales, opacities, viewmats, Ks, width, height, near_plane, far_plane, eps2d)
    if sh_degree is not None:
        dirs = means[None, :, :] - camera_centres(viewmats)[:, None, :]
        coeffs = values if values.ndim == 4 else values[None].expand(n_cameras, -1, -1, -1)
        per_camera = sh_to_color(sh_degree, coeffs, dirs)
    else:
        per_camera = values if values.ndim == 3 else values[None].expand(n_cameras, -1, -1)
    opac = opacities[None].expand(n_cameras, -1)
    colors, depth_sum, alpha = stages.composite(proj.means2d, proj.conics, opac, per_camera, proj.radii, proj.depths, width, height)
    if backgrounds is not None:
        colors = colors + backgrounds[:, None, None, :] * (1.0 - alpha)
    depth = depth_sum / alpha.clamp_min(1e-10)
    meta = {
        "means2d": proj.means2d,
        "radii": proj.radii,
        "depths": proj.depths,
        "conics": proj.conics,
        "width": width,
        "height": height,
        "tile_size": torch_backend.TILE_SIZE,
        "n_cameras": n_cameras,
        "gaussian_ids": None,
        "backend": chosen,
    }
    return RenderOutput(colors, depth, alpha, meta)


def camera_tensors(cameras: Sequence[Any], device: torch.device | str) -> tuple[torch.Tensor, torch.Tensor]:
    """(viewmats (C,4,4), Ks (C,3,3)) float32 on `device` from `sadgs.scene.Camera`s."""
    if len(cameras) == 0:
        raise ValueError("camera_tensors: no cameras given")
    viewmats = torch.tensor(np.stack([np.asarray(c.world_to_camera, dtype=np.float64) for c in cameras]), dtype=torch.float32)
    Ks = torch.tensor(np.stack([np.asarray(c.K, dtype=np.float64) for c in cameras]), dtype=torch.float32)
    return viewmats.to(device), Ks.to(device)


def _background_tensor(background: BackgroundLike, n_cameras: int, channels: int, like: torch.Tensor) -> Optional[torch.Tensor]:
    if background is None:
        return None
    bg = torch.as_tensor(np.asarray(background, dtype=np.float64) if not torch.is_tensor(background) else background)
    bg = bg.to(device=like.device, dtype=like.dtype)
    if bg.ndim == 0:
        bg = bg.expand(channels)
    if bg.ndim == 1:
        bg = bg[None].expand(n_cameras, -1)
    if tuple(bg.shape) != (n_cameras, channels):
        raise ValueError(f"render_gaussians: background has shape {tuple(bg.shape)}, expected ({channels},) or ({n_cameras}, {channels})")
    return bg


def render_gaussians(
    g: Any,
    cameras: Sequence[Any],
    *,
    channels: Literal["rgb", "features"] = "rgb",
    sh_degree: Optional[int] = None,
    background: BackgroundLike = None,
    backend: str = "auto",
    pixel_scale: float = 1.0,
) -> RenderOutput:
    """Render a raw-parameter `Gaussians` (activations applied here) into same-sized `Camera`s.

    channels="rgb" renders SH colour up to `sh_degree` (default: all the model has); "features" renders
    `g.features`. `pixel_scale`: the cameras are this many times the resolution the Gaussians were trained
    at. The low-pass is defined in training pixels, so it is scaled by pixel_scale²: the render is the
    trained image sampled more finely. With the unscaled 0.3 px² filter, Gaussians that only the wider training
    filter made visible (thin objects, silhouettes) render too thin and leave gaps.
    """
    sizes = {(int(c.width), int(c.height)) for c in cameras}
    if len(sizes) != 1:
        raise ValueError(f"render_gaussians: cameras must share one image size, got {sorted(sizes)}")
    (width, height), = sizes
    viewmats, Ks = camera_tensors(cameras, g.means.device)
    viewmats, Ks = viewmats.to(g.means.dtype), Ks.to(g.means.dtype)
    if channels == "rgb":
        values = g.sh_coeffs()
        degree = g.sh_degree if sh_degree is None else sh_degree
        n_out = 3
    elif channels == "features":
        if g.features is None:
            raise ValueError("render_gaussians: channels='features' but these Gaussians have no features")
        values, degree, n_out = g.features, None, g.features.shape[-1]
    else:
        raise ValueError(f"render_gaussians: channels must be 'rgb' or 'features', got {channels!r}")
    return rasterize(
        g.means, g.quats, g.scales, g.opacities, values, viewmats, Ks, width, height,
        sh_degree=degree, backgrounds=_background_tensor(background, len(cameras), n_out, g.means), backend=backend,
        eps2d=LOWPASS_EPS2D * pixel_scale**2,
    )
