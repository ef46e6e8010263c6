"""The native CPU backend: `csrc/rasterize_cpu.cpp` (C++17 + OpenMP), compiled on first use and cached.

Projection and SH stay in PyTorch (autograd); the extension does tile binning, per-tile depth sort, blending
and its hand-written backward. The build goes to `$SADGS_CACHE/extensions` (default
`~/.cache/sadgs/extensions`), in a folder named after the torch version and a hash of the source, so a changed
kernel or torch rebuilds. Without a working compiler, `available()` is False after one warning and
`rasterize` falls back to the `torch` backend.
"""

from __future__ import annotations

import functools
import hashlib
import os
import sys
import warnings
from pathlib import Path
from types import ModuleType
from typing import Any, Optional

import torch

SOURCE = Path(__file__).with_name("csrc") / "rasterize_cpu.cpp"
CFLAGS = ["-O3", "-fopenmp", "-fno-trapping-math"]
"""-fno-trapping-math (no FP traps; results unchanged) lets GCC vectorise the clamped exp; -ffast-math gave no
measurable gain and no -march, so one build runs on any x86-64. The source is C++17; torch's own default
standard (C++20 for torch 2.15) is left in place for its headers."""


def cache_root() -> Path:
    base = os.environ.get("SADGS_CACHE")
    return (Path(base) if base else Path.home() / ".cache" / "sadgs") / "extensions"


def build_directory() -> Path:
    digest = hashlib.sha256(SOURCE.read_bytes() + " ".join(CFLAGS).encode()).hexdigest()[:12]
    return cache_root() / f"rasterize_cpu-torch{torch.__version__.replace('+', '_')}-{digest}"


@functools.lru_cache(maxsize=1)
def _extension() -> Optional[ModuleType]:
    from torch.utils import cpp_extension

    directory = build_directory()
    try:
        directory.mkdir(parents=True, exist_ok=True)
        if not any(directory.glob("*.so")):
            print(f"sadgs: compiling the native CPU rasterizer (once, about a minute) into {directory}", file=sys.stderr)
        return cpp_extension.load(
            name="sadgs_rasterize_cpu",
            sources=[str(SOURCE)],
            extra_cflags=CFLAGS,
            extra_ldflags=["-fopenmp"],
            build_directory=str(directory),
            verbose=False,
        )
    except Exception as exc:  # no compiler, no ninja, a read-only cache...: the torch backend still works
        lines = str(exc).strip().splitlines() or [type(exc).__name__]
        reason = next((line.strip() for line in lines if "error" in line.lower()), lines[0])[:300]
        warnings.warn(f"sadgs: the native CPU rasterizer could not be built ({reason}); using the slower torch backend")
        return None


def available() -> bool:
    """Whether the native extension is built (building it now if needed)."""
    return _extension() is not None


class _Composite(torch.autograd.Function):
    @staticmethod
    def forward(ctx: Any, means2d, conics, opacities, values, radii, depths, width: int, height: int):  # type: ignore[override]
        ext = _extension()
        means2d, conics, opacities, values = (t.detach().contiguous() for t in (means2d, conics, opacities, values))
        offsets, ids = ext.bin_gaussians(means2d, radii.contiguous(), depths.detach().to(means2d.dtype).contiguous(), width, height)
        rendered, transmittance, last, _ = ext.composite_forward(means2d, conics, opacities, values, offsets, ids, width, height)
        ctx.save_for_backward(means2d, conics, opacities, values, offsets, ids, transmittance, last)
        ctx.size = (width, height)
        return rendered, (1.0 - transmittance)[..., None]

    @staticmethod
    def backward(ctx: Any, grad_rendered, grad_alpha):  # type: ignore[override]
        means2d, conics, opacities, values, offsets, ids, transmittance, last = ctx.saved_tensors
        if grad_rendered is None:
            grad_rendered = torch.zeros(transmittance.shape + (values.shape[-1],), dtype=values.dtype)
        if grad_alpha is None:
            grad_alpha = torch.zeros_like(transmittance)
        else:
            grad_alpha = grad_alpha[..., 0]
        width, height = ctx.size
        grads = _extension().composite_backward(
            means2d, conics, opacities, values, offsets, ids, transmittance, last,
            grad_rendered.contiguous(), grad_alpha.contiguous(), width, height,
        )
        return (*grads, None, None, None, None)


def composite(
    means2d: torch.Tensor,
    conics: torch.Tensor,
    opacities: torch.Tensor,
    values: torch.Tensor,
    radii: torch.Tensor,
    depths: torch.Tensor,
    width: int,
    height: int,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Inputs (C, N, ·) on the CPU; outputs (C, H, W, D) blended values and (C, H, W, 1) alpha, no background."""
    return _Composite.apply(means2d, conics, opacities, values, radii, depths, int(width), int(height))


def blended_pairs(means2d: torch.Tensor, conics: torch.Tensor, opacities: torch.Tensor, radii: torch.Tensor,
                  depths: torch.Tensor, width: int, height: int) -> int:
    """How many pixel–Gaussian pairs the forward blends (the benchmark's work measure)."""
    ext = _extension()
    m, cn, op = (t.detach().contiguous() for t in (means2d, conics, opacities))
    offsets, ids = ext.bin_gaussians(m, radii.contiguous(), depths.detach().to(m.dtype).contiguous(), width, height)
    empty = torch.zeros(m.shape[0], m.shape[1], 0, dtype=m.dtype)
    return int(ext.composite_forward(m, cn, op, empty, offsets, ids, width, height)[3])
