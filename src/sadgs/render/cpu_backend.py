"""The native CPU backend: `csrc/rasterize_cpu.cpp` (C++17 + OpenMP), compiled on first use and cached.

The extension does the EWA projection (forward and hand-written backward, parallel over Gaussians), tile
binning, per-tile depth sort, blending and its hand-written backward (in a fixed summation order under
`sadgs.render.set_deterministic(True)`); SH evaluation stays in PyTorch. The build
goes to `$SADGS_CACHE/extensions` (default `~/.cache/sadgs/extensions`), in a folder named after the torch version and a hash of the source, so a changed
kernel or torch rebuilds; the hash also covers the source's folder, so each checkout keeps its own build.
Without a working compiler, `available()` is False after one warning and `rasterize` falls back to the `torch`
backend.
"""

from __future__ import annotations

import functools
import hashlib
import os
import platform
import sys
import warnings
from pathlib import Path
from types import ModuleType
from typing import Any, Callable, Optional

import torch

from . import projection
from .backend import Composite
from .determinism import deterministic
from .projection import LOWPASS_EPS2D, Projection

SOURCE = Path(__file__).with_name("csrc") / "rasterize_cpu.cpp"
PORTABLE_CFLAGS = ["-O3", "-fopenmp", "-fno-trapping-math"]
"""-fno-trapping-math (no FP traps; results unchanged) lets GCC vectorise the clamped exp; -ffast-math gave no
measurable gain. The source is C++17; torch's own default standard (C++20 for torch 2.15) is left in place for
its headers."""
HOST_CFLAGS = PORTABLE_CFLAGS + ["-march=native"]
"""The extension is compiled on the machine that runs it, so it is tuned for that CPU: with AVX2/AVX-512 the
blending loops run 1.3-1.6x faster than SSE2-only code (`benchmarks/rasterize.py`). A compiler that refuses
-march=native gets the portable flags instead."""


def cache_root() -> Path:
    base = os.environ.get("SADGS_CACHE")
    return (Path(base) if base else Path.home() / ".cache" / "sadgs") / "extensions"


def host_signature() -> str:
    """The CPU's architecture and instruction-set flags: a host-tuned build is only reused on the same kind of
    CPU, even when the cache folder is shared between machines (a home directory on NFS)."""
    signature = platform.machine() + platform.processor()
    try:
        with open("/proc/cpuinfo") as cpuinfo:
            signature += next((line for line in cpuinfo if line.startswith(("flags", "Features"))), "")
    except OSError:
        pass
    return signature


def torch_install() -> str:
    """Where this torch lives: the build commands name its headers and libraries by path, so two environments
    (a fresh clone's venv beside another) sharing one folder would rebuild it for each other in turn."""
    return str(Path(torch.__file__).resolve().parent)


def source_directory() -> str:
    """Where this checkout's kernel source lives: the build commands name it by path too, so two checkouts (a
    worktree beside its main clone) sharing one folder would likewise rebuild it for each other in turn."""
    return str(SOURCE.resolve().parent)


def build_directory(cflags: list[str] = HOST_CFLAGS, *, host: Optional[str] = None, torch_dir: Optional[str] = None,
                    source_dir: Optional[str] = None) -> Path:
    """The cache folder of a build with `cflags` of this source on this host and torch install (each None:
    this machine's, `host_signature`, `torch_install`, `source_directory`)."""
    host = (host_signature() if host is None else host) if "-march=native" in cflags else ""
    torch_dir = torch_install() if torch_dir is None else torch_dir
    source_dir = source_directory() if source_dir is None else source_dir
    key = SOURCE.read_bytes() + " ".join(cflags).encode() + host.encode() + torch_dir.encode() + source_dir.encode()
    digest = hashlib.sha256(key).hexdigest()[:12]
    return cache_root() / f"rasterize_cpu-torch{torch.__version__.replace('+', '_')}-{digest}"


def _build(cflags: list[str]) -> ModuleType:
    from torch.utils import cpp_extension

    directory = build_directory(cflags)
    directory.mkdir(parents=True, exist_ok=True)
    if not any(directory.glob("*.so")):
        print(f"sadgs: compiling the native CPU rasterizer (once, about a minute) into {directory}", file=sys.stderr)
    return cpp_extension.load(
        name="sadgs_rasterize_cpu",
        sources=[str(SOURCE)],
        extra_cflags=cflags,
        extra_ldflags=["-fopenmp"],
        build_directory=str(directory),
        verbose=False,
    )


def build_with_fallback(build: Callable[[list[str]], ModuleType]) -> ModuleType:
    """`build` with the host-tuned flags, else (a compiler without -march=native: some clang builds) the portable ones."""
    try:
        return build(HOST_CFLAGS)
    except Exception:
        return build(PORTABLE_CFLAGS)


@functools.lru_cache(maxsize=1)
def _extension() -> Optional[ModuleType]:
    try:
        return build_with_fallback(_build)
    except Exception as exc:  # no compiler, no ninja, a read-only cache...: the torch backend still works
        lines = str(exc).strip().splitlines() or [type(exc).__name__]
        reason = next((line.strip() for line in lines if "error" in line.lower()), lines[0])[:300]
        warnings.warn(f"sadgs: the native CPU rasterizer could not be built ({reason}); using the slower torch backend")
        return None


def available() -> bool:
    """Whether the native extension is built (building it now if needed)."""
    return _extension() is not None


class _Project(torch.autograd.Function):
    @staticmethod
    def forward(ctx: Any, means, quats, scales, opacities, viewmats, Ks, width: int, height: int, near: float, far: float,
                eps2d: float):  # type: ignore[override]
        ext = _extension()
        inputs = [t.detach().contiguous() for t in (means, quats, scales, opacities, viewmats, Ks)]
        means2d, conics, depths, radii, valid = ext.project_forward(*inputs, width, height, near, far, eps2d)
        ctx.save_for_backward(*inputs[:3], *inputs[4:], valid)
        ctx.settings = (width, height, near, far, eps2d)
        ctx.mark_non_differentiable(radii)
        return means2d, conics, depths, radii

    @staticmethod
    def backward(ctx: Any, grad_means2d, grad_conics, grad_depths, _grad_radii):  # type: ignore[override]
        means, quats, scales, viewmats, Ks, valid = ctx.saved_tensors
        shape = valid.shape
        grad_means2d = torch.zeros(shape + (2,), dtype=means.dtype) if grad_means2d is None else grad_means2d
        grad_conics = torch.zeros(shape + (3,), dtype=means.dtype) if grad_conics is None else grad_conics
        grad_depths = torch.zeros(shape, dtype=means.dtype) if grad_depths is None else grad_depths
        grads = _extension().project_backward(
            means, quats, scales, viewmats, Ks, valid, grad_means2d, grad_conics, grad_depths, *ctx.settings
        )
        return (*grads, None, None, None, None, None, None, None, None)


def project(means: torch.Tensor, quats: torch.Tensor, scales: torch.Tensor, opacities: torch.Tensor,
            viewmats: torch.Tensor, Ks: torch.Tensor, width: int, height: int, near_plane: float = 0.01,
            far_plane: float = 1e10, eps2d: float = LOWPASS_EPS2D) -> Projection:
    """`projection.project` in the native extension with a hand-written backward (to means, quats, scales).
    It has no gradient to the cameras, so when `viewmats` or `Ks` need one the reference projection runs."""
    if viewmats.requires_grad or Ks.requires_grad:
        return projection.project(means, quats, scales, opacities, viewmats, Ks, width, height, near_plane, far_plane, eps2d)
    means2d, conics, depths, radii = _Project.apply(
        means, quats, scales, opacities, viewmats, Ks, int(width), int(height), float(near_plane), float(far_plane), float(eps2d)
    )
    return Projection(means2d=means2d, conics=conics, depths=depths, radii=radii)


class _Composite(torch.autograd.Function):
    @staticmethod
    def forward(ctx: Any, means2d, conics, opacities, values, radii, depths, width: int, height: int):  # type: ignore[override]
        ext = _extension()
        means2d, conics, opacities, values = (t.detach().contiguous() for t in (means2d, conics, opacities, values))
        offsets, ids = ext.bin_gaussians(means2d, radii.contiguous(), depths.detach().to(means2d.dtype).contiguous(), width, height)
        rendered, transmittance, last, _, boxes, work = ext.composite_forward(
            means2d, conics, opacities, values, offsets, ids, width, height
        )
        ctx.save_for_backward(means2d, conics, opacities, values, offsets, ids, boxes, work, transmittance, last)
        ctx.settings = (width, height, deterministic())
        # The depth channel is returned on its own: slicing it off outside would cost two zero-filled
        # image-sized gradients (slice backward) and their sum in every backward.
        return rendered[..., :-1], rendered[..., -1:], (1.0 - transmittance)[..., None]

    @staticmethod
    def backward(ctx: Any, grad_leading, grad_last, grad_alpha):  # type: ignore[override]
        means2d, conics, opacities, values, offsets, ids, boxes, work, transmittance, last = ctx.saved_tensors
        shape = transmittance.shape
        if grad_leading is None:
            grad_leading = torch.zeros(shape + (values.shape[-1] - 1,), dtype=values.dtype)
        if grad_last is None:
            grad_last = torch.zeros(shape + (1,), dtype=values.dtype)
        if grad_alpha is None:
            grad_alpha = torch.zeros_like(transmittance)
        else:
            grad_alpha = grad_alpha[..., 0]
        grads = _extension().composite_backward(
            means2d, conics, opacities, values, offsets, ids, boxes, work, transmittance, last,
            grad_leading.contiguous(), grad_last.contiguous(), grad_alpha.contiguous(), *ctx.settings,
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
) -> Composite:
    """Inputs (C, N, ·) on the CPU; the depths are blended as one more channel of the values. The backward
    sums in a fixed order when `sadgs.render.deterministic()` was on at this call."""
    with_depth = torch.cat([values, depths[..., None]], dim=-1)
    return Composite(*_Composite.apply(means2d, conics, opacities, with_depth, radii, depths, int(width), int(height)))


def blended_pairs(means2d: torch.Tensor, conics: torch.Tensor, opacities: torch.Tensor, radii: torch.Tensor,
                  depths: torch.Tensor, width: int, height: int) -> int:
    """How many pixel–Gaussian pairs the forward blends (the benchmark's work measure)."""
    ext = _extension()
    m, cn, op = (t.detach().contiguous() for t in (means2d, conics, opacities))
    offsets, ids = ext.bin_gaussians(m, radii.contiguous(), depths.detach().to(m.dtype).contiguous(), width, height)
    empty = torch.zeros(m.shape[0], m.shape[1], 0, dtype=m.dtype)
    return int(ext.composite_forward(m, cn, op, empty, offsets, ids, width, height)[3])
