"""Points from the known cameras alone: which views overlap, their depth bounds, the image pairs worth
matching, and **frustum** samples (points along the training cameras' rays between their near and far bounds,
LLFF's bounds, else estimated from where the cameras' views overlap, coloured by the pixels they come from).
`PointSet` is what both initialisations (this and `triangulate`) give the geometry stage.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Optional, Sequence

import numpy as np

from sadgs.config import TriangulationConfig
from sadgs.geometry.sift import ImageSource
from sadgs.scene.types import Camera


@dataclass
class PointSet:
    """Points in the capture's world frame with their colours, and how they were made."""

    points: np.ndarray
    """(N, 3) float32."""
    colors: np.ndarray
    """(N, 3) uint8."""
    report: dict[str, Any] = field(default_factory=dict)


# ---- geometry of the known cameras ---------------------------------------------------------------------
def _sees(points: np.ndarray, cam: Camera) -> np.ndarray:
    """Which world points (N, 3) lie in front of `cam` and project inside its image."""
    p = points @ cam.world_to_camera[:3, :3].T + cam.world_to_camera[:3, 3]
    z = p[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (p @ cam.K.T)[:, :2] / z[:, None]
    return (z > 1e-9) & (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cam.height)


def _rays(cam: Camera, pixels: np.ndarray) -> np.ndarray:
    """World-frame directions (N, 3) through pixel coordinates, scaled to unit camera z (so t is z-depth)."""
    d_cam = np.concatenate([pixels, np.ones((len(pixels), 1))], axis=1) @ np.linalg.inv(cam.K).T
    return d_cam @ cam.world_to_camera[:3, :3]


def _pixel_grid(cam: Camera, per_side: int) -> np.ndarray:
    """A per_side × per_side grid of pixel coordinates at cell centres over the whole image."""
    u = (np.arange(per_side) + 0.5) * cam.width / per_side
    v = (np.arange(per_side) + 0.5) * cam.height / per_side
    return np.stack(np.meshgrid(u, v), axis=-1).reshape(-1, 2)


GRID = 8
"""Rays per image side for the bounds estimate and the frustum overlaps (64 rays per view)."""
DEPTHS = 64
"""Depths per ray on the bounds estimate's log grid, 0.01 to 100 scene extents (16 per factor 10)."""
DEPTH_SAMPLES = 8
"""Depths per ray for the frustum overlaps, uniform in disparity between the bounds."""


def estimate_depth_bounds(cameras: Sequence[Camera], extent: float) -> np.ndarray:
    """(n, 2) near/far z-depths per camera from where the views overlap, for captures without bounds.

    Along rays through a grid over each image, a depth belongs to the scene when at least half as many other
    cameras see that point as see the best-seen point of the view: where the cameras look together. A view
    no other camera overlaps keeps the whole grid (0.01 to 100 extents)."""
    depths = extent * np.geomspace(1e-2, 1e2, DEPTHS)
    bounds = np.empty((len(cameras), 2))
    for i, cam in enumerate(cameras):
        dirs = _rays(cam, _pixel_grid(cam, GRID))
        points = (cam.center[None, None] + depths[None, :, None] * dirs[:, None, :]).reshape(-1, 3)
        seen = np.zeros(len(points))
        for j, other in enumerate(cameras):
            if j != i:
                seen += _sees(points, other)
        if seen.max() <= 0:
            bounds[i] = depths[0], depths[-1]
            continue
        kept = (seen >= 0.5 * seen.max()).reshape(len(dirs), DEPTHS).any(axis=0)
        bounds[i] = depths[kept].min(), depths[kept].max()
    return bounds


def depth_bounds(cameras: Sequence[Camera], extent: float) -> tuple[np.ndarray, str]:
    """(n, 2) near/far per camera: the capture's own (LLFF) bounds when every camera has them, else estimated."""
    if all(c.depth_range is not None for c in cameras):
        return np.array([c.depth_range for c in cameras], dtype=np.float64), "capture"
    return estimate_depth_bounds(cameras, extent), "estimated from the views' overlap"


def _disparity_samples(near: float, far: float, count: int) -> np.ndarray:
    return 1.0 / np.linspace(1.0 / near, 1.0 / far, count)


def frustum_overlap(cameras: Sequence[Camera], bounds: np.ndarray) -> np.ndarray:
    """(n, n) symmetric overlap of the views, for choosing pairs to match. For camera i, samples fill its
    frustum (grid rays × depths uniform in disparity between its bounds); camera j shares a sample it sees
    with weight cos θ, θ the angle between the two lines of sight to it (0 beyond 90°): opposite cameras see
    the same volume but not the same surfaces, and SIFT matches fade as the viewpoint turns. A pair's overlap
    is the smaller of its two mean shares; the diagonal is 0."""
    n = len(cameras)
    shared = np.zeros((n, n))
    for i, cam in enumerate(cameras):
        dirs = _rays(cam, _pixel_grid(cam, GRID))
        t = _disparity_samples(*bounds[i], DEPTH_SAMPLES)
        points = (cam.center[None, None] + t[None, :, None] * dirs[:, None, :]).reshape(-1, 3)
        sight_i = points - cam.center
        sight_i /= np.linalg.norm(sight_i, axis=1, keepdims=True)
        for j, other in enumerate(cameras):
            if j == i:
                continue
            sight_j = points - other.center
            sight_j /= np.maximum(np.linalg.norm(sight_j, axis=1, keepdims=True), 1e-12)
            cos = np.clip(np.sum(sight_i * sight_j, axis=1), 0.0, 1.0)
            shared[i, j] = np.mean(cos * _sees(points, other))
    return np.minimum(shared, shared.T)


def _top_neighbours(overlap: np.ndarray, k: int) -> list[set[int]]:
    """For each view, the k views overlapping it most (only views that overlap it at all)."""
    out = []
    for i, row in enumerate(overlap):
        order = [j for j in np.argsort(-row, kind="stable") if j != i and row[j] > 0]
        out.append(set(order[:k]))
    return out


def choose_pairs(cameras: Sequence[Camera], bounds: np.ndarray, cfg: TriangulationConfig) -> tuple[str, list[tuple[int, int]]]:
    """The matching mode (`auto` resolved, see `TriangulationConfig.matching`) and its pairs (i < j)."""
    n = len(cameras)
    k = max(1, min(cfg.neighbors, n - 1))
    mode = cfg.matching
    neighbours: Optional[list[set[int]]] = None
    if mode in ("auto", "frustum"):
        neighbours = _top_neighbours(frustum_overlap(cameras, bounds), k)
    if mode == "auto":
        if n <= 2 * k + 1:
            mode = "exhaustive"
        elif all(i + 1 in neighbours[i] for i in range(n - 1)):  # type: ignore[index]
            mode = "sequential"
        else:
            mode = "frustum"
    if mode == "exhaustive":
        pairs = [(i, j) for i in range(n) for j in range(i + 1, n)]
    elif mode == "sequential":
        pairs = [(i, j) for i in range(n) for j in range(i + 1, min(i + k, n - 1) + 1)]
    else:
        pairs = sorted({(min(i, j), max(i, j)) for i in range(n) for j in neighbours[i]})  # type: ignore[index]
    return mode, pairs


# ---- the frustum samples -------------------------------------------------------------------------------
def frustum_points(cameras: Sequence[Camera], images: ImageSource, bounds: np.ndarray, count: int,
                   rng: np.random.Generator) -> PointSet:
    """`count` points, the same number from each camera: a random pixel, a depth uniform in disparity between
    the camera's near and far bound (NeRF's sampling for unbounded depth), the pixel's colour."""
    per_camera = np.full(len(cameras), count // len(cameras))
    per_camera[: count % len(cameras)] += 1
    points, colors = [], []
    for i, (cam, m) in enumerate(zip(cameras, per_camera)):
        if m == 0:
            continue
        pixels = rng.random((m, 2)) * [cam.width, cam.height]
        near, far = bounds[i]
        t = 1.0 / (1.0 / near + rng.random(m) * (1.0 / far - 1.0 / near))
        points.append(cam.center + t[:, None] * _rays(cam, pixels))
        image = images(i)
        colors.append(image[pixels[:, 1].astype(int), pixels[:, 0].astype(int)])
    if not points:
        return PointSet(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8), {"method": "frustum"})
    return PointSet(np.concatenate(points).astype(np.float32), np.concatenate(colors).astype(np.uint8),
                    {"method": "frustum"})
