"""Image metrics for training and evaluation: SSIM as 3DGS computes it, PSNR, and optional LPIPS.

SSIM uses an 11×11 Gaussian window (σ = 1.5) with zero padding, averaged over pixels and channels, as in
3DGS's `utils/loss_utils.py`. The window is separable, so it is applied as two 1-D convolutions: the same
numbers as the 2-D window, at a fraction of the cost on a CPU.
"""

from __future__ import annotations

import importlib.util
from functools import lru_cache
from pathlib import Path
from typing import Callable

import torch
import torch.nn.functional as F

SSIM_WINDOW = 11
SSIM_SIGMA = 1.5
_C1 = 0.01**2
_C2 = 0.03**2


@lru_cache(maxsize=8)
def _gaussian_1d(size: int, sigma: float, dtype: torch.dtype, device: str) -> torch.Tensor:
    x = torch.arange(size, dtype=torch.float64) - size // 2
    g = torch.exp(-(x**2) / (2 * sigma**2))
    return (g / g.sum()).to(dtype=dtype, device=device)


def _blur(x: torch.Tensor, size: int, sigma: float) -> torch.Tensor:
    """Separable Gaussian blur of (B, C, H, W) with zero padding (each channel on its own)."""
    channels = x.shape[1]
    g = _gaussian_1d(size, sigma, x.dtype, str(x.device))
    pad = size // 2
    x = F.conv2d(x, g.view(1, 1, 1, size).expand(channels, 1, 1, size), padding=(0, pad), groups=channels)
    return F.conv2d(x, g.view(1, 1, size, 1).expand(channels, 1, size, 1), padding=(pad, 0), groups=channels)


def ssim(a: torch.Tensor, b: torch.Tensor, size: int = SSIM_WINDOW, sigma: float = SSIM_SIGMA) -> torch.Tensor:
    """Mean SSIM of two images (H, W, 3) or batches (B, H, W, 3) in [0, 1]; differentiable."""
    if a.shape != b.shape:
        raise ValueError(f"ssim: shapes differ: {tuple(a.shape)} vs {tuple(b.shape)}")
    if a.ndim == 3:
        a, b = a[None], b[None]
    a = a.permute(0, 3, 1, 2)
    b = b.permute(0, 3, 1, 2)
    channels = a.shape[1]
    # One grouped convolution for the five local statistics.
    stats = _blur(torch.cat([a, b, a * a, b * b, a * b], dim=1), size, sigma)
    mu_a, mu_b, aa, bb, ab = torch.split(stats, channels, dim=1)
    mu_aa, mu_bb, mu_ab = mu_a * mu_a, mu_b * mu_b, mu_a * mu_b
    var_a, var_b, cov = aa - mu_aa, bb - mu_bb, ab - mu_ab
    ssim_map = ((2 * mu_ab + _C1) * (2 * cov + _C2)) / ((mu_aa + mu_bb + _C1) * (var_a + var_b + _C2))
    return ssim_map.mean()


def psnr(a: torch.Tensor, b: torch.Tensor) -> float:
    """PSNR in dB of images in [0, 1] (the rendered image clamped to [0, 1] first)."""
    mse = torch.mean((a.clamp(0, 1) - b) ** 2).item()
    return float("inf") if mse == 0 else -10.0 * torch.log10(torch.tensor(mse)).item()


def lpips_scorer() -> tuple[Callable[[torch.Tensor, torch.Tensor], float] | None, str]:
    """An LPIPS (VGG, as 3DGS reports) scorer when the `lpips` package and its backbone weights are already on
    this machine, else None and the reason. Nothing is downloaded."""
    if importlib.util.find_spec("lpips") is None:
        return None, "skipped: the lpips package is not installed"
    hub = Path(torch.hub.get_dir()) / "checkpoints"
    if not any(hub.glob("vgg16-*.pth")):
        return None, f"skipped: no VGG16 weights in {hub} (LPIPS would download them)"
    import lpips  # type: ignore[import-not-found]

    model = lpips.LPIPS(net="vgg", verbose=False).eval()

    def score(render: torch.Tensor, target: torch.Tensor) -> float:
        with torch.no_grad():
            x = render.clamp(0, 1).permute(2, 0, 1)[None] * 2 - 1
            y = target.permute(2, 0, 1)[None] * 2 - 1
            return float(model(x, y).item())

    return score, "lpips-vgg"
