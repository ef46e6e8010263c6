"""Sparse points as SfM would give them: surface points seen by several images, with colours and tracks."""

from __future__ import annotations

import numpy as np

from sadgs.synthetic.geometry import Primitive, cast_rays
from sadgs.scene.types import Camera

VISIBILITY_TOLERANCE = 1e-6
"""A camera sees a surface point when its ray's first hit lies within this distance (metres) of the point."""


def project(camera: Camera, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates (N×2, pixel centres at +0.5) and camera z of world points."""
    cam = np.einsum("ij,kj->ki", camera.world_to_camera[:3, :3], points) + camera.world_to_camera[:3, 3]
    z = cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = np.stack([camera.K[0, 0] * cam[:, 0] / z + camera.K[0, 2], camera.K[1, 1] * cam[:, 1] / z + camera.K[1, 2]], axis=1)
    return uv, z


def visible_from(primitives: list[Primitive], camera: Camera, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Which points the camera sees (inside the image, in front, unoccluded) and their pixel positions."""
    uv, z = project(camera, points)
    inside = (z > 1e-6) & (uv[:, 0] >= 0) & (uv[:, 0] < camera.width) & (uv[:, 1] >= 0) & (uv[:, 1] < camera.height)
    seen = np.zeros(len(points), dtype=bool)
    idx = np.flatnonzero(inside)
    if idx.size:
        offsets = points[idx] - camera.center
        dist = np.linalg.norm(offsets, axis=1)
        hits = cast_rays(primitives, camera.center, offsets / dist[:, None])
        seen[idx] = np.abs(hits.t - dist) <= VISIBILITY_TOLERANCE
    return seen, uv


def sample_sparse_points(
    primitives: list[Primitive],
    cameras: list[Camera],
    surface_points: list[np.ndarray],
    surface_colors: list[np.ndarray],
    count: int,
    min_track: int,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray, list[list[tuple[int, float, float]]]]:
    """Draw `count` pixel-centre surface points from random views, find every image that sees each one,
    and keep those seen by at least `min_track` images. Returns points (N×3), colours (N×3 uint8) and
    per-point tracks of (camera index, x, y)."""
    views = rng.integers(0, len(cameras), size=count)
    points, colors = [], []
    for view in range(len(cameras)):
        n = int((views == view).sum())
        flat = surface_points[view].reshape(-1, 3)
        finite = np.flatnonzero(np.isfinite(flat).all(axis=1))
        if n == 0 or finite.size == 0:
            continue
        pick = rng.choice(finite, size=min(n, finite.size), replace=False)
        points.append(flat[pick])
        colors.append(surface_colors[view].reshape(-1, 3)[pick])
    pts = np.concatenate(points) if points else np.zeros((0, 3))
    cols = np.concatenate(colors) if colors else np.zeros((0, 3))
    tracks: list[list[tuple[int, float, float]]] = [[] for _ in range(len(pts))]
    for index, camera in enumerate(cameras):
        seen, uv = visible_from(primitives, camera, pts)
        for p in np.flatnonzero(seen):
            tracks[p].append((index, float(uv[p, 0]), float(uv[p, 1])))
    keep = [i for i, t in enumerate(tracks) if len(t) >= min_track]
    rgb8 = np.clip(np.round(cols[keep] * 255.0), 0, 255).astype(np.uint8)
    return pts[keep], rgb8, [tracks[i] for i in keep]
