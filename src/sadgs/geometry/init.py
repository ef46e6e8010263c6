"""Initial Gaussians from a scene: one per sparse point (3DGS's init), or random points the cameras see."""

from __future__ import annotations

import numpy as np
import torch

from sadgs.errors import input_error
from sadgs.gaussians.model import Gaussians, num_sh_bases, rgb_to_sh0
from sadgs.scene.types import Camera, Scene

_MIN_DIST2 = 1e-7
"""Floor on the squared neighbour distance (3DGS clamps `distCUDA2` the same way) so duplicates get a size."""


def knn_log_scales(points: np.ndarray, k: int = 3) -> np.ndarray:
    """log of the root-mean-square distance to each point's k nearest neighbours (3DGS's `distCUDA2`)."""
    from scipy.spatial import cKDTree

    n = len(points)
    if n < 2:
        return np.zeros(n, dtype=np.float32)
    k_eff = min(k, n - 1)
    dist, _ = cKDTree(points).query(points, k=k_eff + 1)
    dist2 = np.maximum((dist[:, 1:] ** 2).mean(axis=1), _MIN_DIST2)
    return (0.5 * np.log(dist2)).astype(np.float32)


def _visible_in_any(points: np.ndarray, cameras: list[Camera]) -> np.ndarray:
    """Which points project inside at least one camera's image, in front of it."""
    visible = np.zeros(len(points), dtype=bool)
    homogeneous = np.concatenate([points, np.ones((len(points), 1))], axis=1)
    for cam in cameras:
        p_cam = homogeneous @ cam.world_to_camera.T
        z = p_cam[:, 2]
        in_front = z > 1e-6
        uv = p_cam[:, :3] @ cam.K.T
        with np.errstate(divide="ignore", invalid="ignore"):
            u = uv[:, 0] / uv[:, 2]
            v = uv[:, 1] / uv[:, 2]
        visible |= in_front & (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height)
    return visible


def random_points_in_view(scene: Scene, count: int, rng: np.random.Generator) -> np.ndarray:
    """`count` points uniform in the box of half-size `extent` around the scene centre, kept only where at
    least one training camera sees them (rejection sampling), so no Gaussian starts outside every view."""
    cameras = scene.train_cameras or scene.cameras
    center = np.asarray(scene.center, dtype=np.float64)
    kept: list[np.ndarray] = []
    total = 0
    for _ in range(100):
        candidates = center + (rng.random((max(count, 1024), 3)) * 2 - 1) * scene.extent
        inside = candidates[_visible_in_any(candidates, cameras)]
        kept.append(inside)
        total += len(inside)
        if total >= count:
            break
    if total == 0:
        raise input_error(scene.root, "no random initial point is visible from any training camera",
                          "check the camera poses, or provide sparse points")
    return np.concatenate(kept)[:count].astype(np.float32)


def initial_gaussians(scene: Scene, sh_degree: int, init_opacity: float, knn: int, random_points: int,
                      seed: int) -> Gaussians:
    """3DGS init: means at the points, isotropic log-scales from the k-NN distance, identity rotation,
    opacity `init_opacity` (stored as a logit), DC colour from the point colours, higher SH bands zero."""
    rng = np.random.default_rng(seed)
    if scene.points is not None and len(scene.points) > 0:
        points = np.asarray(scene.points, dtype=np.float32)
        if scene.point_colors is not None:
            colors = np.asarray(scene.point_colors, dtype=np.float32) / 255.0
        else:
            colors = np.full_like(points, 0.5)
    else:
        if random_points <= 0:
            raise input_error(scene.root, "the scene has no sparse points and --geometry.init-random-points is 0",
                              "set --geometry.init-random-points to a positive number")
        points = random_points_in_view(scene, random_points, rng)
        colors = rng.random(points.shape).astype(np.float32)
    n = len(points)
    log_scale = torch.from_numpy(knn_log_scales(points, knn))
    quats = torch.zeros(n, 4)
    quats[:, 0] = 1.0
    opacity = torch.full((n,), float(init_opacity))
    return Gaussians(
        means=torch.from_numpy(points).clone(),
        quats=quats,
        log_scales=log_scale[:, None].repeat(1, 3),
        logit_opacities=torch.logit(opacity),
        sh0=rgb_to_sh0(torch.from_numpy(colors))[:, None, :].clone(),
        shN=torch.zeros(n, num_sh_bases(sh_degree) - 1, 3),
    )
