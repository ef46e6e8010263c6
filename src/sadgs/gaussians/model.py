"""The Gaussian parameter container: raw (pre-activation) tensors, as 3DGS stores them in its PLY."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import torch

SH_C0 = 0.28209479177387814


def num_sh_bases(degree: int) -> int:
    return (degree + 1) ** 2


def rgb_to_sh0(rgb: torch.Tensor) -> torch.Tensor:
    """Colour in [0,1] to the SH DC coefficient (3DGS's RGB2SH)."""
    return (rgb - 0.5) / SH_C0


@dataclass
class Gaussians:
    """N Gaussians. All tensors are raw: activations are applied when rendering.

    means (N,3); quats (N,4) wxyz, not necessarily normalised; log_scales (N,3); logit_opacities (N,);
    sh0 (N,1,3) SH DC; shN (N,K-1,3) higher SH bands (K = (degree+1)^2, coefficient-major);
    features (N,d) optional semantic features.
    """

    means: torch.Tensor
    quats: torch.Tensor
    log_scales: torch.Tensor
    logit_opacities: torch.Tensor
    sh0: torch.Tensor
    shN: torch.Tensor
    features: Optional[torch.Tensor] = None

    def __len__(self) -> int:
        return int(self.means.shape[0])

    @property
    def sh_degree(self) -> int:
        return int(round((self.shN.shape[1] + 1) ** 0.5)) - 1

    @property
    def scales(self) -> torch.Tensor:
        return torch.exp(self.log_scales)

    @property
    def opacities(self) -> torch.Tensor:
        return torch.sigmoid(self.logit_opacities)

    def sh_coeffs(self) -> torch.Tensor:
        """(N, K, 3) SH coefficients, DC first."""
        return torch.cat([self.sh0, self.shN], dim=1)

    def to(self, device: torch.device | str) -> "Gaussians":
        return Gaussians(**{k: (v.to(device) if v is not None else None) for k, v in self.__dict__.items()})

    def subset(self, index: torch.Tensor) -> "Gaussians":
        """The Gaussians selected by a boolean mask or an index tensor."""
        return Gaussians(**{k: (v[index] if v is not None else None) for k, v in self.__dict__.items()})

    def validate(self) -> None:
        """Check that every tensor has N rows and the documented shape."""
        n = len(self)
        expected = {
            "means": (n, 3),
            "quats": (n, 4),
            "log_scales": (n, 3),
            "logit_opacities": (n,),
        }
        for name, shape in expected.items():
            got = tuple(getattr(self, name).shape)
            if got != shape:
                raise ValueError(f"Gaussians.{name} has shape {got}, expected {shape}")
        if tuple(self.sh0.shape) != (n, 1, 3):
            raise ValueError(f"Gaussians.sh0 has shape {tuple(self.sh0.shape)}, expected ({n}, 1, 3)")
        if self.shN.ndim != 3 or self.shN.shape[0] != n or self.shN.shape[2] != 3:
            raise ValueError(f"Gaussians.shN has shape {tuple(self.shN.shape)}, expected ({n}, K-1, 3)")
        if self.features is not None and (self.features.ndim != 2 or self.features.shape[0] != n):
            raise ValueError(f"Gaussians.features has shape {tuple(self.features.shape)}, expected ({n}, d)")
