"""Initial Gaussians: one per point (3DGS's init), the points chosen by `--geometry.init`: the capture's
sparse points, points triangulated from the known poses, frustum samples along the training rays, or random
points the cameras see; never more than a share of the Gaussian cap, so that densification can grow them."""

from __future__ import annotations

import tempfile
import warnings
from pathlib import Path
from typing import Any, Optional

import numpy as np
import torch

from sadgs.config import DataConfig, GeometryConfig
from sadgs.errors import input_error
from sadgs.gaussians.model import Gaussians, num_sh_bases, rgb_to_sh0
from sadgs.geometry.frustum import PointSet
from sadgs.geometry.sift import ImageSource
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


def gaussians_from_points(points: np.ndarray, colors: np.ndarray, sh_degree: int, init_opacity: float,
                          knn: int) -> Gaussians:
    """3DGS init: means at the points, isotropic log-scales from the k-NN distance, identity rotation,
    opacity `init_opacity` (stored as a logit), DC colour from `colors` (floats in [0, 1]), higher SH bands zero."""
    points = np.asarray(points, dtype=np.float32)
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
        sh0=rgb_to_sh0(torch.from_numpy(np.asarray(colors, dtype=np.float32)))[:, None, :].clone(),
        shN=torch.zeros(n, num_sh_bases(sh_degree) - 1, 3),
    )


# ---- choosing the initial points ------------------------------------------------------------------------
def initial_budget(cfg: GeometryConfig) -> int:
    """The most initial Gaussians: `init_max_share` of the densification cap (what a run starts with at most,
    whatever the initialisation)."""
    return max(1, int(cfg.init_max_share * cfg.densify.max_gaussians))


def sampled_count(cfg: GeometryConfig, root: Path) -> int:
    """How many points the random and frustum initialisations draw: `init_random_points`, within the budget."""
    if cfg.init_random_points <= 0:
        raise input_error(root, f"--geometry.init {cfg.init} draws --geometry.init-random-points points, which is 0",
                          "set --geometry.init-random-points to a positive number")
    return min(cfg.init_random_points, initial_budget(cfg))


def resolved_init(cfg: GeometryConfig, scene: Scene) -> str:
    """`auto` made concrete: the capture's points when it has some, else triangulation."""
    if cfg.init != "auto":
        return cfg.init
    return "sparse" if scene.points is not None and len(scene.points) > 0 else "triangulate"


def _frustum(scene: Scene, images: ImageSource, count: int, rng: np.random.Generator) -> PointSet:
    """Frustum samples of the training views, between their bounds (the capture's, else estimated)."""
    from sadgs.geometry.frustum import depth_bounds, frustum_points

    bounds, source = depth_bounds(scene.train_cameras, scene.extent)
    result = frustum_points(scene.train_cameras, images, bounds, count, rng)
    result.report["depth_bounds"] = source
    return result


def _triangulated(scene: Scene, cfg: GeometryConfig, data_cfg: DataConfig, images: ImageSource, run: Any,
                  rng: np.random.Generator, progress: bool) -> PointSet:
    """Triangulated points (kept in `run`'s RUN/points/, or a temporary folder without a run), topped up with
    frustum samples when pycolmap cannot run or finds fewer than `triangulation.min_points`."""
    from sadgs.geometry.points_stage import triangulated_points
    from sadgs.geometry.triangulate import triangulate
    from sadgs.scene.pycolmap_api import triangulation_unavailable

    missing = triangulation_unavailable()
    if missing is not None:
        count = sampled_count(cfg, scene.root)
        warnings.warn(f"{missing}: the geometry starts from {count} frustum samples along the training rays "
                      "instead of triangulated points")
        result = _frustum(scene, images, count, rng)
        result.report["instead_of"] = f"triangulate ({missing})"
        return result
    if run is not None:
        found = triangulated_points(run, scene, data_cfg, cfg.triangulation, images, progress=progress)
    else:
        with tempfile.TemporaryDirectory(prefix="sadgs-points-") as tmp:
            found = triangulate(scene.train_cameras, images, scene.extent, cfg.triangulation, Path(tmp) / "points",
                                progress=progress, where=scene.root)
    summary = {k: found.report.get(k) for k in ("mean_reprojection_error_px", "mean_track_length", "matching",
                                                 "seconds_per_image")}
    report = {"method": "triangulate", "triangulated": len(found.points), **summary}
    if len(found.points) >= cfg.triangulation.min_points:
        return PointSet(found.points, found.colors, report)
    count = max(sampled_count(cfg, scene.root) - len(found.points), 0)
    start = f"them and {count}" if len(found.points) else str(count)
    warnings.warn(f"{scene.root}: triangulation found {len(found.points)} points (fewer than "
                  f"--geometry.triangulation.min-points {cfg.triangulation.min_points}): the geometry starts from "
                  f"{start} frustum samples along the training rays")
    extra = _frustum(scene, images, count, rng)
    report["frustum_samples"] = count
    return PointSet(np.concatenate([found.points, extra.points]), np.concatenate([found.colors, extra.colors]), report)


def check_init(scene: Scene, cfg: GeometryConfig) -> str:
    """The initialisation `cfg.init` resolves to for `scene`, after the checks that need no work (so that
    `sadgs run` can make them before any stage): `sparse` needs the capture's points, `random` and `frustum`
    a positive `init_random_points`, `triangulate` two training views."""
    from sadgs.geometry.triangulate import require_two_views

    method = resolved_init(cfg, scene)
    if method == "sparse" and (scene.points is None or len(scene.points) == 0):
        raise input_error(scene.root, "--geometry.init sparse: the capture has no sparse points",
                          "use --geometry.init auto to triangulate them from the poses")
    if method in ("random", "frustum"):
        sampled_count(cfg, scene.root)
    if method == "triangulate":
        require_two_views(scene.train_cameras, scene.root)
    return method


def seed_points(scene: Scene, cfg: GeometryConfig, data_cfg: DataConfig, images: ImageSource, *,
                run: Optional[Any] = None, progress: bool = True) -> PointSet:
    """The initial points `cfg.init` asks for (see `GeometryConfig.init`), at most `initial_budget(cfg)` of
    them (a random subset beyond it); `images` are the training views' photos, `run` the
    `sadgs.run_folder.RunFolder` whose RUN/points/ keeps triangulated points. The report says what was done."""
    rng = np.random.default_rng(cfg.seed)
    method = check_init(scene, cfg)
    if method == "sparse":
        colors = (np.asarray(scene.point_colors, dtype=np.uint8) if scene.point_colors is not None
                  else np.full((len(scene.points), 3), 128, dtype=np.uint8))
        chosen = PointSet(np.asarray(scene.points, dtype=np.float32), colors, {"method": "sparse"})
    elif method == "random":
        points = random_points_in_view(scene, sampled_count(cfg, scene.root), rng)
        colors = np.round(rng.random(points.shape) * 255).astype(np.uint8)
        chosen = PointSet(points, colors, {"method": "random"})
    elif method == "frustum":
        chosen = _frustum(scene, images, sampled_count(cfg, scene.root), rng)
    else:
        chosen = _triangulated(scene, cfg, data_cfg, images, run, rng, progress)
    budget = initial_budget(cfg)
    if len(chosen.points) > budget:
        keep = np.sort(rng.choice(len(chosen.points), budget, replace=False))
        chosen.report["subsampled_from"] = len(chosen.points)
        chosen = PointSet(chosen.points[keep], chosen.colors[keep], chosen.report)
    chosen.report["points"] = len(chosen.points)
    return chosen
