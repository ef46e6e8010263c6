"""Random test scenes for the rasterizer tests (shared by the test files in this folder)."""

from __future__ import annotations

import math

import torch


def look_at_camera(width: int, height: int, dtype: torch.dtype = torch.float32, offset: float = 0.0):
    """One pinhole camera near the origin looking down +z (OpenCV axes): (viewmat (4,4), K (3,3))."""
    angle = 0.1 + offset
    rot = torch.tensor(
        [[math.cos(angle), 0.0, math.sin(angle)], [0.0, 1.0, 0.0], [-math.sin(angle), 0.0, math.cos(angle)]],
        dtype=dtype,
    )
    viewmat = torch.eye(4, dtype=dtype)
    viewmat[:3, :3] = rot
    viewmat[:3, 3] = torch.tensor([0.05, -0.1 + offset, 0.2], dtype=dtype)
    focal = 0.9 * max(width, height)
    K = torch.tensor([[focal, 0.0, width / 2 + 0.3], [0.0, focal * 1.05, height / 2 - 0.2], [0.0, 0.0, 1.0]], dtype=dtype)
    return viewmat, K


def random_gaussians(n: int, seed: int, dtype: torch.dtype = torch.float32, hard_cases: bool = True) -> dict:
    """Gaussians in front of the camera; with `hard_cases`, some behind it, off screen, huge and degenerate."""
    gen = torch.Generator().manual_seed(seed)
    means = torch.empty(n, 3, dtype=dtype)
    means[:, :2] = (torch.rand(n, 2, generator=gen, dtype=dtype) - 0.5) * 2.4
    means[:, 2] = 2.0 + 3.0 * torch.rand(n, generator=gen, dtype=dtype)
    quats = torch.randn(n, 4, generator=gen, dtype=dtype)
    scales = 0.02 + 0.25 * torch.rand(n, 3, generator=gen, dtype=dtype)
    opacities = 0.05 + 0.9 * torch.rand(n, generator=gen, dtype=dtype)
    if hard_cases and n >= 8:
        means[0, 2] = -1.0  # behind the camera
        means[1] = torch.tensor([40.0, 0.0, 3.0], dtype=dtype)  # off screen
        scales[2] = torch.tensor([30.0, 25.0, 40.0], dtype=dtype)  # covers everything
        scales[3] = torch.tensor([0.0, 0.0, 0.0], dtype=dtype)  # a point: only the 0.3 px blur remains
        scales[4] = torch.tensor([0.3, 0.0, 1e-8], dtype=dtype)  # a needle
        means[5, 2] = 0.005  # in front of the camera but before the near plane
        opacities[6] = 0.002  # below 1/255: never drawn
        opacities[7] = 0.9999  # alpha clamps at 0.999
    return {"means": means, "quats": quats, "scales": scales, "opacities": opacities}
