"""EWA splatting of 3D Gaussians into pinhole cameras, with gsplat 1.5.3's conventions.

Σ2D = J W Σ Wᵀ Jᵀ + eps2d·I (J clamps the view direction to 1.3× the field of view, as 3DGS and gsplat do).
The screen-space extent follows gsplat: per axis, radius = ceil(extend·sqrt(Σ2D_ii)) with the opacity-aware
extend = min(3.33, sqrt(2·ln(255·o))), the axis-aligned box of the ellipse outside which alpha < 1/255. We
use gsplat's rule rather than 3·sqrt(max eigenvalue) so that `meta["radii"]` and the tile lists are the same
for every backend. A Gaussian is valid iff near ≤ z ≤ far, det(Σ2D) > 0, o ≥ 1/255, everything is finite and
its box touches the image; invalid Gaussians get radii 0, means2d 0 and conics 0.

This module is the reference (the `torch` backend uses it); the `cpu` backend runs the same formulas in the same
order natively (`csrc/rasterize_cpu.cpp`, hand-written backward) and is tested against it.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

ALPHA_THRESHOLD = 1.0 / 255.0
MAX_EXTEND = 3.33


class Projection(NamedTuple):
    means2d: torch.Tensor
    """(C, N, 2) pixel coordinates of the centres (pixel centres sit at +0.5)."""
    conics: torch.Tensor
    """(C, N, 3) upper triangle (a, b, c) of the inverse 2D covariance."""
    depths: torch.Tensor
    """(C, N) camera-space z."""
    radii: torch.Tensor
    """(C, N, 2) int32 per-axis pixel extent; 0 where invalid."""


def quat_to_rotmat(quats: torch.Tensor) -> torch.Tensor:
    """Rotation matrices (N, 3, 3) from quaternions (N, 4) wxyz, normalised here."""
    w, x, y, z = torch.nn.functional.normalize(quats, dim=-1).unbind(-1)
    rows = [
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ]
    return torch.stack(rows, dim=-1).reshape(quats.shape[:-1] + (3, 3))


def covariances(quats: torch.Tensor, scales: torch.Tensor) -> torch.Tensor:
    """World covariances Σ = R S Sᵀ Rᵀ (N, 3, 3)."""
    m = quat_to_rotmat(quats) * scales[..., None, :]
    return m @ m.transpose(-1, -2)


LOWPASS_EPS2D = 0.3
"""3DGS's screen-space low-pass: eps2d px² added to every projected covariance (gsplat's default)."""


def project(
    means: torch.Tensor,
    quats: torch.Tensor,
    scales: torch.Tensor,
    opacities: torch.Tensor,
    viewmats: torch.Tensor,
    Ks: torch.Tensor,
    width: int,
    height: int,
    near_plane: float = 0.01,
    far_plane: float = 1e10,
    eps2d: float = LOWPASS_EPS2D,
) -> Projection:
    """Project N Gaussians into C cameras (differentiable w.r.t. means, quats, scales)."""
    rot = viewmats[:, :3, :3]
    trans = viewmats[:, :3, 3]
    means_c = torch.einsum("cij,nj->cni", rot, means) + trans[:, None, :]
    # Σ_cam = M Mᵀ with M = R_view R_q S; the 2×2 projection J Σ_cam Jᵀ is written out elementwise because
    # batched 3×3 matmuls over C·N tiny matrices are slow on the CPU.
    m_world = quat_to_rotmat(quats) * scales[..., None, :]  # (N, 3, 3)
    m_cam = torch.einsum("cij,njk->cnik", rot, m_world)  # (C, N, 3, 3)
    r0, r1, r2 = m_cam.unbind(-2)
    s00, s01, s02 = (r0 * r0).sum(-1), (r0 * r1).sum(-1), (r0 * r2).sum(-1)
    s11, s12, s22 = (r1 * r1).sum(-1), (r1 * r2).sum(-1), (r2 * r2).sum(-1)
    x, y, z = means_c.unbind(-1)
    in_depth = (z >= near_plane) & (z <= far_plane)
    # Gaussians outside the depth range are invalid; give them a harmless z so no inf/NaN enters the graph.
    z_safe = torch.where(in_depth, z, torch.ones_like(z))

    fx, fy = Ks[:, 0, 0, None], Ks[:, 1, 1, None]
    cx, cy = Ks[:, 0, 2, None], Ks[:, 1, 2, None]
    tan_fovx, tan_fovy = 0.5 * width / fx, 0.5 * height / fy
    lim_x_pos, lim_x_neg = (width - cx) / fx + 0.3 * tan_fovx, cx / fx + 0.3 * tan_fovx
    lim_y_pos, lim_y_neg = (height - cy) / fy + 0.3 * tan_fovy, cy / fy + 0.3 * tan_fovy
    rz = 1.0 / z_safe
    tx = z_safe * torch.minimum(lim_x_pos, torch.maximum(-lim_x_neg, x * rz))
    ty = z_safe * torch.minimum(lim_y_pos, torch.maximum(-lim_y_neg, y * rz))
    # J = [[j00, 0, j02], [0, j11, j12]]
    j00, j11 = fx * rz, fy * rz
    j02, j12 = -fx * tx * rz * rz, -fy * ty * rz * rz
    a = j00 * j00 * s00 + 2 * j00 * j02 * s02 + j02 * j02 * s22 + eps2d
    b = j00 * j11 * s01 + j00 * j12 * s02 + j02 * j11 * s12 + j02 * j12 * s22
    c = j11 * j11 * s11 + 2 * j11 * j12 * s12 + j12 * j12 * s22 + eps2d
    det = a * c - b * b
    means2d = torch.stack([fx * x * rz + cx, fy * y * rz + cy], dim=-1)

    with torch.no_grad():
        opac = opacities.detach().expand(z.shape)
        valid = in_depth & (det > 0) & torch.isfinite(det) & torch.isfinite(means2d).all(-1)
        valid &= opac >= ALPHA_THRESHOLD
        extend = torch.clamp(torch.sqrt(2.0 * torch.log(opac.clamp_min(ALPHA_THRESHOLD) / ALPHA_THRESHOLD)), max=MAX_EXTEND)
        radius = torch.stack(
            [torch.ceil(extend * torch.sqrt(a.detach().clamp_min(0))), torch.ceil(extend * torch.sqrt(c.detach().clamp_min(0)))],
            dim=-1,
        )
        mx, my = means2d.detach().unbind(-1)
        valid &= (mx + radius[..., 0] > 0) & (mx - radius[..., 0] < width)
        valid &= (my + radius[..., 1] > 0) & (my - radius[..., 1] < height)
        radius = torch.where(valid[..., None], radius.nan_to_num(0.0).clamp(max=2**30), 0.0)
        radii = radius.to(torch.int32)

    safe_det = torch.where(valid, det, torch.ones_like(det))
    conics = torch.stack([c / safe_det, -b / safe_det, a / safe_det], dim=-1)
    conics = torch.where(valid[..., None], conics, torch.zeros_like(conics))
    means2d = torch.where(valid[..., None], means2d, torch.zeros_like(means2d))
    return Projection(means2d=means2d, conics=conics, depths=z, radii=radii)


def tile_ranges(means2d: torch.Tensor, radii: torch.Tensor, tile_size: int, tiles_x: int, tiles_y: int) -> torch.Tensor:
    """(..., 4) int64 tile box [x0, x1) × [y0, y1) of each Gaussian, gsplat's `isect_tiles` rule."""
    centre = means2d.detach().double() / tile_size
    half = radii.double() / tile_size
    lo = torch.floor(centre - half)
    hi = torch.ceil(centre + half)
    x0, y0 = lo.unbind(-1)
    x1, y1 = hi.unbind(-1)
    boxes = torch.stack(
        [x0.clamp(0, tiles_x), x1.clamp(0, tiles_x), y0.clamp(0, tiles_y), y1.clamp(0, tiles_y)], dim=-1
    ).long()
    return torch.where((radii > 0).all(-1)[..., None], boxes, torch.zeros_like(boxes))
