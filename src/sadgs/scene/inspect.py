"""`sadgs inspect DATA`: what a capture holds (format, cameras, resolution, split, points, priors) or what is wrong."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated

import tyro

from sadgs.config import DataConfig, PresetName
from sadgs.scene.types import Scene


def describe_scene(path: Path, data: DataConfig) -> list[str]:
    """The report's lines; raises SadgsError on bad input, including an image that fails PIL's verify."""
    from sadgs.scene import load_scene
    from sadgs.scene.images import verify_image

    scene = load_scene(path, data)
    for camera in scene.cameras:
        verify_image(camera.image_path)
    cams = scene.cameras
    sizes = Counter(f"{c.width}x{c.height}" for c in cams)
    models = Counter(c.source_model for c in cams)
    folders = Counter(_relative(c.image_path.parent, scene.root) + "/" for c in cams)
    undistorted = sum(c.distortion is not None for c in cams)
    if data.test_list is not None:
        rule = "explicit test list"
    elif data.test_every:
        rule = f"every {data.test_every}th image held out"
    else:
        rule = "no test views"
    lines = [
        f"scene       {scene.root}",
        f"format      {scene.format}",
        f"cameras     {len(cams)}",
        f"resolution  {_counts(sizes)} (downscale {data.downscale})",
        f"images      {_counts(folders)}",
        f"models      {_counts(models)}" + (f"; {undistorted} undistorted to pinhole on load" if undistorted else ""),
        f"split       train {len(scene.train_cameras)}, test {len(scene.test_cameras)} ({rule})",
        f"points      {_points_line(scene)}",
        f"extent      centre ({', '.join(f'{v:.3f}' for v in scene.center)}), radius {scene.extent:.3f}",
    ]
    if any(c.depth_range is not None for c in cams):
        near = min(c.depth_range[0] for c in cams if c.depth_range)
        far = max(c.depth_range[1] for c in cams if c.depth_range)
        lines.append(f"bounds      near {near:.3f}, far {far:.3f}")
    root = scene.root
    lines.append(f"object_mask {_presence(root / 'object_mask', '*')}")
    lines.append(f"descriptions {'present (descriptions.json)' if (root / 'descriptions.json').is_file() else 'absent'}")
    lines.append(f"label       {_presence(root / 'label', '*.json')}")
    return lines


def _points_line(scene: Scene) -> str:
    """The capture's point count, and for a capture without points what the geometry stage will start from
    (its default `--geometry.init auto`)."""
    from sadgs.scene.pycolmap_api import triangulation_unavailable

    if scene.points is not None and len(scene.points) > 0:
        return f"{len(scene.points)} sparse points"
    missing = triangulation_unavailable()
    if missing is None and len(scene.train_cameras) >= 2:
        return ("0 sparse points: geometry will triangulate them from the poses (pycolmap; "
                "`sadgs points DATA --out RUN` runs it alone)")
    why = missing or "fewer than 2 training views to triangulate from"
    return f"0 sparse points: geometry will start from points sampled along the training rays ({why})"


def _relative(path: Path, root: Path) -> str:
    return str(path.relative_to(root)) if path.is_relative_to(root) else str(path)


def _presence(folder: Path, pattern: str) -> str:
    if not folder.is_dir():
        return "absent"
    count = sum(1 for p in folder.rglob(pattern) if p.is_file())
    return f"present ({count} {pattern} files in {folder.name}/)"


def _counts(counter: Counter) -> str:
    return ", ".join(f"{key} ×{n}" for key, n in counter.most_common())


@dataclass
class InspectCommand:
    """Print what a capture folder holds, or the one-line reason it cannot be read."""

    path: Annotated[tyro.conf.Positional[Path], tyro.conf.arg(metavar="DATA")]
    """Scene folder (COLMAP sparse/0, LLFF poses_bounds.npy, or transforms.json)."""
    data: DataConfig = field(default_factory=DataConfig)
    preset: PresetName = "paper"

    def run(self) -> int:
        for line in describe_scene(self.path, self.data):
            print(line)
        return 0
