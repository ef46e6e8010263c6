"""Real spherical harmonics up to degree 3, evaluated as 3DGS / gsplat do (colour = clamp_min(SH + 0.5, 0))."""

from __future__ import annotations

import torch

C0 = 0.28209479177387814
C1 = 0.4886025119029199
C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792, 0.5462742152960396)
C3 = (
    -0.5900435899266435,
    2.890611442640554,
    -0.4570457994644658,
    0.3731763325901154,
    -0.4570457994644658,
    1.445305721320277,
    -0.5900435899266435,
)

MAX_SH_DEGREE = 3


def sh_bases(degree: int, dirs: torch.Tensor) -> torch.Tensor:
    """The (degree+1)^2 real SH basis values at unit directions `dirs` (..., 3), in the 3DGS sign convention."""
    if not 0 <= degree <= MAX_SH_DEGREE:
        raise ValueError(f"sh_degree must be in 0..{MAX_SH_DEGREE}, got {degree}")
    x, y, z = dirs.unbind(-1)
    bases = [torch.full_like(x, C0)]
    if degree >= 1:
        bases += [-C1 * y, C1 * z, -C1 * x]
    if degree >= 2:
        xx, yy, zz = x * x, y * y, z * z
        bases += [
            C2[0] * x * y,
            C2[1] * y * z,
            C2[2] * (2.0 * zz - xx - yy),
            C2[3] * x * z,
            C2[4] * (xx - yy),
        ]
    if degree >= 3:
        bases += [
            C3[0] * y * (3.0 * xx - yy),
            C3[1] * x * y * z,
            C3[2] * y * (4.0 * zz - xx - yy),
            C3[3] * z * (2.0 * zz - 3.0 * xx - 3.0 * yy),
            C3[4] * x * (4.0 * zz - xx - yy),
            C3[5] * z * (xx - yy),
            C3[6] * x * (xx - 3.0 * yy),
        ]
    return torch.stack(bases, dim=-1)


def sh_to_color(degree: int, coeffs: torch.Tensor, dirs: torch.Tensor) -> torch.Tensor:
    """Colour (..., 3) from SH coefficients (..., K, 3) seen along `dirs` (..., 3), which need not be unit.

    Only the first (degree+1)^2 coefficients are used, so a model can raise its active degree during training.
    """
    n_bases = (degree + 1) ** 2
    if coeffs.shape[-2] < n_bases:
        raise ValueError(f"sh_degree {degree} needs {n_bases} SH coefficients, got {coeffs.shape[-2]}")
    unit = torch.nn.functional.normalize(dirs, dim=-1)
    bases = sh_bases(degree, unit)
    color = (bases[..., :, None] * coeffs[..., :n_bases, :]).sum(dim=-2)
    return torch.clamp_min(color + 0.5, 0.0)
