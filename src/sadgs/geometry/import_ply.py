"""Start from an existing 3DGS: a trained splat's PLY becomes the geometry stage instead of a training run.

Users have splats from graphdeco 3DGS (`point_cloud/iteration_30000/point_cloud.ply`), gsplat's exporter or
nerfstudio's `ns-export gaussian-splat`. The later stages render the splat through the capture's cameras,
so it must lie in the capture's frame (the world coordinates of its cameras and sparse points). A splat in
another frame would not fail anywhere downstream; it would quietly give a semantic field of the wrong
pixels. `measure_alignment` therefore measures, before anything is written:

- `visible`: the share of the 90% most opaque Gaussian centres that lie in front of at least one training
  camera and project inside its image;
- `point_distance` (when the capture has sparse points): the median distance from a sparse point to the
  nearest of those centres, over the median distance of the sparse points from their median (the size of
  what was reconstructed; the cameras' extent would make an orbit around a small object look tiny);
- `photo_psnr`: the mean PSNR of renders of up to 8 training views at ≤ 160 px against their own photos,
  and `other_view_psnr`, the same renders against the photo of the view half the list away: a splat in the
  capture's frame reproduces its own photo, one in another frame matches it no better than an unrelated
  view's photo (a baseline that adapts to how much a scene's views look alike).

`check_alignment` accepts a splat when `visible` ≥ MIN_VISIBLE and either its Gaussians sit on the sparse
points (`point_distance` ≤ MAX_POINT_DISTANCE) or its renders reproduce the photos (`photo_psnr −
other_view_psnr` ≥ MIN_PHOTO_GAIN_DB, rendered only when the points do not settle it). Either kind of
agreement suffices: a splat made from the sparse points renders the photos poorly (gain 0.0–0.4 dB), and
noisy sparse points can sit far from a well trained splat (the tiny test scene's: 0.24). Misaligned splats
failed both in every case measured.

The thresholds come from `measure_alignment` on bird (÷8), fern (÷2), fox (÷8) and the tiny test scene, for
aligned splats (one Gaussian per sparse point, coloured by it; 500-iteration demo-preset trainings, 300 on
the tiny scene) and the same splats scaled ×2, ×0.5 and ×1.2 (about the origin and the scene centre),
translated by the extent and by 0.2× the extent, rotated 90° and 180°, normalised as nerfstudio's
dataparser does, or replaced by another capture's splat; see each threshold.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional

import numpy as np
import torch

from sadgs.config import PipelineConfig
from sadgs.errors import SadgsError, input_error
from sadgs.gaussians.model import Gaussians
from sadgs.io import write_json
from sadgs.run_folder import RunFolder
from sadgs.runtime import Runtime
from sadgs.scene.types import Camera, Scene

STAGE = "geometry"
TRAINING_OUTPUTS = ("checkpoint.pt", "training_curve.png")
"""What only a training writes: removed when an import replaces a finished training, so the folder
describes the import (and nothing looks resumable)."""

OPAQUE_SHARE = 0.9
"""The figures use the most opaque 90% of the Gaussians: near-transparent ones (floaters, pruning leftovers)
say little about where the scene is."""
VISIBLE_SAMPLE = 20_000
"""`visible` is measured on a fixed random sample of this many centres: its standard error is under 0.4%,
and 200 cameras take about a second."""
PHOTO_VIEWS = 8
PHOTO_LONG_SIDE = 160

MIN_VISIBLE = 0.5
"""Aligned splats: 0.994–1.000 on every capture. Misaligned ones often stay in view (a transform about the
scene centre keeps an orbit's object in every frame), so this only catches gross errors: 0.000 for fern's
splat rotated 90° or in nerfstudio's frame, 0.029 for fox's translated by the extent."""
MAX_POINT_DISTANCE = 0.06
"""Aligned: 0 for point splats, 0.005 (fern) and 0.032 (bird, 8.8k Gaussians, about the points' own
spacing of 0.026) for trained ones. Misaligned, on the real captures: at least 0.127 (fern translated by its
extent: a forward-facing scene slides along itself), 0.150 (fern rotated 90° about the view axis), 0.209
(bird rotated 180°), 0.219 (bird ×2), 0.641 (bird in nerfstudio's frame), ≥ 0.49 for another capture's
splat. Only subtle errors pass: fern moved by 0.2× its extent (0.045); bird ×1.2 (0.092) does not."""
MIN_PHOTO_GAIN_DB = 5.0
"""Aligned trained splats: 7.5 dB (fox), 8.0 (fern), 10.5 (tiny), 11.0 (bird). Misaligned: at most 1.4 dB
for ×2, ×0.5, translations by the extent, 90°/180° rotations, nerfstudio's frame and other captures' splats
(often negative: the tiny scene rotated 180° scores −7.3); the near misses, 0.2× extent translations and
×1.2, score 1.1–2.2 dB and 1.1 (fox), 2.9 (fern), 3.5 (tiny), 4.4 (bird)."""


@dataclass(frozen=True)
class Alignment:
    """How well an imported splat agrees with a capture's cameras, sparse points and photos."""

    visible: float
    point_distance: Optional[float]
    """None when the capture has no sparse points."""
    photo_psnr: Optional[float]
    """None when the verdict did not need the renders (seconds per million Gaussians on a CPU): most of the
    splat out of view, or the sparse points agreeing."""
    other_view_psnr: Optional[float]
    """None, too, with a single training view."""
    photo_views: int

    def failure(self) -> Optional[str]:
        """What disagrees with the capture, with the measured figures, or None when the splat is accepted:
        most of it in view, and either its Gaussians on the sparse points or its renders on the photos."""
        if self.visible < MIN_VISIBLE:
            return (f"only {self.visible:.0%} of its opaque Gaussians lie in front of a training camera and "
                    f"inside its image (aligned: over {MIN_VISIBLE:.0%})")
        disagreements = []
        if self.point_distance is not None:
            if self.point_distance <= MAX_POINT_DISTANCE:
                return None
            disagreements.append(f"its Gaussians lie {self.point_distance:.3f} scene sizes from the capture's "
                                 f"sparse points (median; aligned: under {MAX_POINT_DISTANCE:g})")
        own, other = self.photo_psnr, self.other_view_psnr
        if own is not None and other is not None:
            if own - other >= MIN_PHOTO_GAIN_DB:
                return None
            disagreements.append(f"its renders of {self.photo_views} training views score {own:.1f} dB PSNR "
                                 f"against their own photos and {other:.1f} dB against other views' "
                                 f"(aligned: {MIN_PHOTO_GAIN_DB:g} dB more on their own)")
        return "; ".join(disagreements) or None

    def to_dict(self) -> dict[str, Any]:
        return {
            "visible": round(self.visible, 4),
            "point_distance": None if self.point_distance is None else round(self.point_distance, 5),
            "photo_psnr": None if self.photo_psnr is None else round(self.photo_psnr, 3),
            "other_view_psnr": None if self.other_view_psnr is None else round(self.other_view_psnr, 3),
            "photo_views": self.photo_views,
            "thresholds": {"min_visible": MIN_VISIBLE, "max_point_distance": MAX_POINT_DISTANCE,
                           "min_photo_gain_db": MIN_PHOTO_GAIN_DB},
        }


def _opaque(g: Gaussians) -> np.ndarray:
    """Centres (float64) of the OPAQUE_SHARE most opaque Gaussians."""
    logits = g.logit_opacities.detach().cpu().numpy()
    keep = max(1, math.ceil(OPAQUE_SHARE * len(logits)))
    index = np.argpartition(-logits, keep - 1)[:keep]
    return g.means.detach().cpu().numpy()[index].astype(np.float64)


def _coarse(camera: Camera, size: Optional[tuple[int, int]] = None) -> Camera:
    """The camera at `size`, or at ≤ PHOTO_LONG_SIDE pixels on its long side (K scaled as the loader does)."""
    if size is None:
        scale = min(1.0, PHOTO_LONG_SIDE / max(camera.width, camera.height))
        size = (max(1, round(camera.width * scale)), max(1, round(camera.height * scale)))
    width, height = size
    K = np.asarray(camera.K, dtype=np.float64).copy()
    K[0, :] *= width / camera.width
    K[1, :] *= height / camera.height
    return dataclasses.replace(camera, K=K, width=width, height=height)


def _photo_figures(scene: Scene, g: Gaussians, runtime: Runtime,
                   background: tuple[float, float, float]) -> tuple[float, Optional[float], int]:
    """Mean PSNR of coarse renders of up to PHOTO_VIEWS training views against their own photos and (with two
    or more views) against the photo of the view half the list away, the baseline of an unrelated image."""
    from sadgs.geometry.metrics import psnr
    from sadgs.render import render_gaussians
    from sadgs.scene import load_image

    train = scene.train_cameras
    picks = sorted({int(i) for i in np.linspace(0, len(train) - 1, min(PHOTO_VIEWS, len(train))).round()})
    g = g.to(runtime.device)
    own, other = [], []
    for k, i in enumerate(picks):
        camera = _coarse(train[i])
        with torch.no_grad():
            render = render_gaussians(g, [camera], background=background, backend=runtime.backend).colors[0]
        own.append(psnr(render, torch.from_numpy(load_image(camera)).to(runtime.device)))
        if len(picks) > 1:
            far = _coarse(train[picks[(k + len(picks) // 2) % len(picks)]], (camera.width, camera.height))
            other.append(psnr(render, torch.from_numpy(load_image(far)).to(runtime.device)))
    return float(np.mean(own)), (float(np.mean(other)) if other else None), len(picks)


def measure_alignment(scene: Scene, g: Gaussians, runtime: Runtime,
                      background: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> Alignment:
    """The figures `check_alignment` judges; the photos (rendered on `background`) only when the verdict
    needs them. Seconds for a million Gaussians; the renders add about 20 s per million on 2 CPU cores."""
    from scipy.spatial import cKDTree

    from sadgs.geometry.init import _visible_in_any

    centres = _opaque(g)
    sample = centres
    if len(sample) > VISIBLE_SAMPLE:
        sample = sample[np.random.default_rng(0).choice(len(sample), VISIBLE_SAMPLE, replace=False)]
    visible = float(_visible_in_any(sample, scene.train_cameras).mean())
    point_distance = None
    if scene.points is not None and len(scene.points) > 0:
        points = np.asarray(scene.points, dtype=np.float64)
        size = float(np.median(np.linalg.norm(points - np.median(points, axis=0), axis=1)))
        nearest, _ = cKDTree(centres).query(points, workers=-1)
        point_distance = float(np.median(nearest)) / max(size, 1e-12)
    if visible < MIN_VISIBLE or (point_distance is not None and point_distance <= MAX_POINT_DISTANCE):
        return Alignment(visible, point_distance, None, None, 0)
    photo_psnr, other_view_psnr, views = _photo_figures(scene, g, runtime, background)
    return Alignment(visible, point_distance, photo_psnr, other_view_psnr, views)


def check_alignment(path: Path, alignment: Alignment) -> None:
    """One-line error when the splat is not in the capture's frame, with the likely fix."""
    problem = alignment.failure()
    if problem is not None:
        raise input_error(
            path, f"this splat is not in the capture's frame: {problem}",
            "import a splat trained on these very poses, from the same COLMAP model or transforms.json; "
            "nerfstudio's ns-export writes its dataparser's normalised frame, so apply the inverse of the "
            "run's dataparser_transforms.json to it first")


def file_identity(path: Path) -> dict[str, Any]:
    """Where an import came from: absolute path, size, modification time and SHA-256."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    stat = path.stat()
    return {"path": str(path.resolve()), "size": stat.st_size,
            "mtime": time.strftime("%Y-%m-%dT%H:%M:%S", time.localtime(stat.st_mtime)), "sha256": digest.hexdigest()}


def import_geometry(source: Path, data: Path, run: RunFolder, pipeline: PipelineConfig, runtime: Runtime, *,
                    resume: bool = False) -> dict[str, Any]:
    """The geometry stage from a splat (`--geometry.from-ply source`): read and check it, then write
    RUN/geometry/point_cloud.ply (standard layout), metrics.json (test PSNR/SSIM, where it came from, the
    alignment figures) and renders/, and mark the stage complete. Nothing is written when a check fails."""
    from sadgs.gaussians.ply import load_ply, save_ply
    from sadgs.geometry.evaluate import FixedGaussians, evaluate_views
    from sadgs.scene import load_scene

    cfg, data_cfg = pipeline.geometry, pipeline.data
    source = Path(source).expanduser()
    stage_dir = run.root / STAGE
    checkpoint_path = stage_dir / "checkpoint.pt"
    if checkpoint_path.exists() and run.stage_status(STAGE) in ("running", "interrupted"):
        raise input_error(checkpoint_path, "an unfinished geometry training is here, which --geometry.from-ply would replace",
                          f"delete {stage_dir} to import {source} instead, or drop --geometry.from-ply and pass --resume")
    if resume:
        raise SadgsError(f"{source}: --resume continues a geometry training; an imported splat has nothing to "
                         "resume (drop --resume)")
    gaussians = dataclasses.replace(load_ply(source), features=None)
    scene = load_scene(Path(data), data_cfg)
    if not scene.train_cameras:
        raise input_error(scene.root, "no training views to check the splat against (every image is a test view)",
                          "lower --data.test-every or shorten --data.test-list")
    background = (float(cfg.background[0]), float(cfg.background[1]), float(cfg.background[2]))
    alignment = measure_alignment(scene, gaussians, runtime, background)
    check_alignment(source, alignment)

    run.set_data(data)
    run.save_config(dataclasses.replace(pipeline, geometry=dataclasses.replace(cfg, from_ply=source.resolve())))
    with run.stage(STAGE) as rec:
        for name in TRAINING_OUTPUTS:  # first, so that an interrupted import never looks resumable
            (stage_dir / name).unlink(missing_ok=True)
        ply_path = stage_dir / "point_cloud.ply"
        save_ply(ply_path, gaussians)
        rec.output(ply_path)
        views = FixedGaussians(scene, gaussians, runtime, background)
        evaluation = evaluate_views(views, scene.test_cameras, data_cfg.max_cache_gb, stage_dir / "renders")
        metrics = {
            "psnr": evaluation["psnr"],
            "ssim": evaluation["ssim"],
            "lpips": evaluation["lpips"],
            "n_test_views": evaluation["n_views"],
            "n_gaussians": len(gaussians),
            "iterations": 0,
            "sh_degree": gaussians.sh_degree,
            "imported_from": file_identity(source),
            "alignment": alignment.to_dict(),
            "backend": runtime.backend,
            "device": str(runtime.device),
            "resolution": [scene.cameras[0].width, scene.cameras[0].height],
            "views": evaluation["views"],
        }
        metrics_path = stage_dir / "metrics.json"
        write_json(metrics_path, metrics)
        rec.output(metrics_path)
        rec.metrics.update({k: metrics[k] for k in ("psnr", "ssim", "n_gaussians", "iterations", "sh_degree")})
        rec.metrics["imported_from"] = metrics["imported_from"]["path"]
    return metrics
