"""The renderer's determinism switch, like `torch.use_deterministic_algorithms` but for `rasterize`.

Off, the `cpu` backend's backward shares the tiles among its threads dynamically (and sums with atomics when a
private gradient copy per thread would not fit its memory budget), so gradients differ in the last bits from
run to run. On, it sums them in a fixed order: results are bit-identical run to run for a fixed thread count,
at the price of a static split of the tiles (and fewer threads where the private copies would not fit). The
`torch` backend is deterministic either way; gsplat's CUDA kernels are not covered.
"""

from __future__ import annotations

_deterministic = False


def set_deterministic(flag: bool) -> None:
    """Make every later `rasterize` (its backward included) sum in a fixed order, or allow the faster orders."""
    global _deterministic
    _deterministic = bool(flag)


def deterministic() -> bool:
    """Whether `rasterize` currently sums in a fixed order (see `set_deterministic`)."""
    return _deterministic
