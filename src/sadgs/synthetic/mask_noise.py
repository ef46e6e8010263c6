"""Mask-level operations behind the tracker's failure modes: array operations on one frame, no spec or tracks.

`leak` grows each track's region into its neighbours' pixels and `bleed` spills it across depth edges onto
what lies behind (both in place), `far_side` cuts a region along a random straight line (split,
inconsistency), `touching_pairs` finds the objects whose pixels meet (merge) and `disc` draws a spurious
fragment. They are their own file because they know nothing of specs, tracks or frames: `tracker_noise.py`
decides which frames and objects each failure touches and records what it did, these only compute pixels.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage


def leak(mask: np.ndarray, rng: np.random.Generator, grow: tuple[int, int]) -> int:
    """Grow every track's region by a random number of pixels in `grow` into other tracks' pixels, in place.
    A pixel goes to the nearest foreign track whose grown region covers it. Returns the pixels changed."""
    present = [int(t) for t in np.unique(mask) if t != 0]
    best = np.full(mask.shape, np.inf)
    winner = np.zeros(mask.shape, dtype=mask.dtype)
    for track in present:
        reach = int(rng.integers(grow[0], grow[1] + 1))
        dist = ndimage.distance_transform_edt(mask != track)
        take = (mask != 0) & (mask != track) & (dist <= reach) & (dist < best)
        best[take] = dist[take]
        winner[take] = track
    changed = winner != 0
    mask[changed] = winner[changed]
    return int(changed.sum())


def far_side(region: np.ndarray, rng: np.random.Generator, share_range: tuple[float, float]) -> np.ndarray:
    """The pixels of `region` beyond a straight cut across a random direction, holding a random share of them."""
    rows, cols = np.nonzero(region)
    angle = rng.uniform(0.0, 2.0 * np.pi)
    share = rng.uniform(*share_range)
    along = rows * np.sin(angle) + cols * np.cos(angle)
    keep = int(round(share * rows.size))
    part = np.zeros(region.shape, dtype=bool)
    if keep > 0:
        beyond = np.argsort(along, kind="stable")[-keep:]
        part[rows[beyond], cols[beyond]] = True
    return part


def touching_pairs(ids: np.ndarray) -> list[tuple[int, int]]:
    """Pairs (a < b) of object ids whose pixels are 4-neighbours somewhere in the frame."""
    pairs = set()
    for a, b in ((ids[:, :-1], ids[:, 1:]), (ids[:-1, :], ids[1:, :])):
        edge = (a != b) & (a > 0) & (b > 0)
        lo, hi = np.minimum(a[edge], b[edge]), np.maximum(a[edge], b[edge])
        pairs.update(zip(lo.tolist(), hi.tolist()))
    return sorted(pairs)


def bleed(mask: np.ndarray, depth: np.ndarray, rng: np.random.Generator, band: tuple[int, int], step: float) -> np.ndarray:
    """Every track's region spills up to a random band width onto the pixels around it that lie behind it (true
    depth ≥ the nearest region pixel's + `step`), in place; a pixel goes to the nearest such track. Returns the
    changed pixels."""
    present = [int(t) for t in np.unique(mask) if t != 0]
    best = np.full(mask.shape, np.inf)
    winner = np.zeros(mask.shape, dtype=mask.dtype)
    for track in present:
        reach = int(rng.integers(band[0], band[1] + 1))
        dist, (near_r, near_c) = ndimage.distance_transform_edt(mask != track, return_indices=True)
        behind = depth >= depth[near_r, near_c] + step
        take = (mask != track) & (dist <= reach) & behind & (dist < best)
        best[take] = dist[take]
        winner[take] = track
    changed = winner != 0
    mask[changed] = winner[changed]
    return changed


def disc(shape: tuple[int, int], row: int, col: int, radius: int) -> np.ndarray:
    """The pixels of an H×W frame within `radius` of (row, col), as a boolean mask."""
    rr, cc = np.ogrid[: shape[0], : shape[1]]
    return (rr - row) ** 2 + (cc - col) ** 2 <= radius * radius
