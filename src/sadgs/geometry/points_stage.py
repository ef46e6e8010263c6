"""Sparse points for captures that have poses but none (LLFF without a model, transforms.json exports): the
run's `points` stage (RUN/points/, reused while its settings hold) and `sadgs points DATA --out RUN`
(`PointsCommand`), which runs the triangulation (`sadgs.geometry.triangulate`) alone.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Sequence

import numpy as np
import tyro

from sadgs.config import DataConfig, GeometryConfig, PresetName, TriangulationConfig, to_dict
from sadgs.errors import input_error
from sadgs.geometry.frustum import PointSet
from sadgs.geometry.sift import ImageSource
from sadgs.geometry.triangulate import DATABASE, MODEL, REPORT, read_points, triangulate
from sadgs.scene.pycolmap_api import triangulation_unavailable
from sadgs.scene.types import Camera, Scene

STAGE = "points"


# ---- the run-folder stage --------------------------------------------------------------------------------
def points_settings(scene: Scene, data_cfg: DataConfig, cfg: TriangulationConfig) -> dict[str, Any]:
    """What a triangulation depends on: a finished one with the same settings is reused."""
    return {"data": to_dict(data_cfg), "triangulation": to_dict(cfg), "images": [c.name for c in scene.train_cameras]}


def triangulated_points(run: Any, scene: Scene, data_cfg: DataConfig, cfg: TriangulationConfig, images: ImageSource,
                        *, progress: bool = True) -> PointSet:
    """RUN/points/ of `run` (a `sadgs.run_folder.RunFolder`): reused when complete with the same settings, else
    triangulated and recorded as the run's `points` stage."""
    from sadgs.io import read_json

    out_dir = run.root / STAGE
    settings = points_settings(scene, data_cfg, cfg)
    if run.is_complete(STAGE) and read_json(out_dir / REPORT).get("settings") == settings:
        return read_points(out_dir)
    with run.stage(STAGE) as record:
        result = triangulate(scene.train_cameras, images, scene.extent, cfg, out_dir, progress=progress,
                             where=scene.root, settings=settings)
        for rel in (DATABASE, MODEL / "points3D.bin", MODEL / "images.bin", MODEL / "cameras.bin", REPORT):
            record.output(out_dir / rel)
        record.metrics.update({k: result.report[k] for k in ("points", "mean_reprojection_error_px",
                                                               "mean_track_length", "seconds_per_image")})
    return result


def image_source(cameras: Sequence[Camera], max_cache_gb: float, root: Path) -> ImageSource:
    """The cameras' photos decoded once (sadgs.geometry.images.ImageCache), as uint8 arrays."""
    from sadgs.geometry.images import ImageCache

    cache = ImageCache(list(cameras), max_cache_gb, root, desc="images")
    return lambda i: np.round(cache[i].numpy() * 255).astype(np.uint8)


@dataclass
class PointsCommand:
    """Triangulate sparse points from the capture's known poses with COLMAP (pycolmap) into RUN/points/
    (database.db, sparse/0, report.json); the geometry stage of the same run then starts from them."""

    scene: Annotated[Path, tyro.conf.Positional, tyro.conf.arg(metavar="DATA")]
    """Capture folder (COLMAP, LLFF or transforms.json); it is only read."""
    out: Path
    """Run folder to write (an existing run's recorded config is the starting point)."""
    preset: PresetName = "paper"
    """Starting values of a new run (see `sadgs geometry --help`)."""
    data: DataConfig = field(default_factory=DataConfig)
    geometry: GeometryConfig = field(default_factory=GeometryConfig)

    def run(self) -> int:
        from sadgs.run_folder import RunFolder
        from sadgs.scene import load_scene

        run = RunFolder(self.out)
        cfg = run.stage_config(self.scene, self, self.preset)
        missing = triangulation_unavailable()
        if missing is not None:
            raise input_error(self.scene, missing, "install pycolmap>=4.2, or train with --geometry.init frustum")
        scene = load_scene(self.scene, cfg.data)
        run.set_data(self.scene)
        run.save_config(cfg)
        images = image_source(scene.train_cameras, cfg.data.max_cache_gb, scene.root)
        result = triangulated_points(run, scene, cfg.data, cfg.geometry.triangulation, images)
        r = result.report
        error = r["mean_reprojection_error_px"]
        print(f"points: {r['points']} points from {r['images']} views ({r['matching']} matching, {r['verified_pairs']}"
              f"/{r['pairs']} pairs verified), mean reprojection error "
              f"{'n/a' if error is None else f'{error:.2f} px'}, mean track length {r['mean_track_length']}, "
              f"{r['seconds_per_image']:.2f} s per view → {self.out / STAGE}")
        return 0
