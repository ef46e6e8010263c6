"""nerfstudio and instant-ngp `transforms.json`.

Poses are OpenGL camera-to-world (x right, y up, looking down −z); OpenCV world-to-camera is
inv(c2w · diag(1, −1, −1, 1)). Intrinsics `fl_x fl_y cx cy w h` come from the top level, overridden per
frame; without `fl_x` the focal length follows from `camera_angle_x` (and `fl_y` from `camera_angle_y`, else
fl_x); without `w`/`h` the image's own size is used; `cx`/`cy` default to the image centre. Distortion
`k1 k2 p1 p2` (and `k3`) is the OpenCV model and is undistorted to pinhole exactly as for COLMAP's OPENCV
cameras (see `sadgs.scene.colmap`). Fisheye and equirectangular `camera_model`s are refused.

instant-ngp specifics: `aabb_scale`, `scale` and `offset` only describe how instant-ngp fits the scene into
its grid and are ignored (poses are kept as stored). `file_path`s may lack the extension (NeRF-synthetic
style; `.png` is tried) and frames come in any order (cameras are sorted by name). fox's `w`/`h` are floats,
and its upstream repository no longer ships 17 of the frames it lists: such captures need
`--data.missing-images skip`. A nerfstudio `ply_file_path` point cloud is read as the sparse points.
"""

from __future__ import annotations

import math
from pathlib import Path, PurePosixPath
from typing import Any, Optional

import numpy as np

from sadgs.config import DataConfig
from sadgs.errors import input_error
from sadgs.io import read_json
from sadgs.scene.images import View, assemble_scene, image_size, keep_view
from sadgs.scene.types import Scene

PINHOLE_MODELS = ("OPENCV", "PINHOLE", "SIMPLE_PINHOLE")
INTRINSIC_KEYS = ("fl_x", "fl_y", "cx", "cy", "w", "h", "camera_angle_x", "camera_angle_y", "k1", "k2", "k3", "p1", "p2")
OPENGL_TO_OPENCV = np.diag([1.0, -1.0, -1.0, 1.0])


def opengl_c2w_to_opencv_w2c(c2w: np.ndarray) -> np.ndarray:
    return np.linalg.inv(c2w @ OPENGL_TO_OPENCV)


def _frame_path(root: Path, file_path: str) -> PurePosixPath:
    """The frame's image path relative to the root, with `.png` added when the file has no extension."""
    relative = PurePosixPath(file_path.replace("\\", "/"))
    if relative.parts and relative.parts[0] == ".":
        relative = PurePosixPath(*relative.parts[1:])
    if not relative.suffix and (root / f"{relative}.png").is_file():
        relative = relative.with_name(relative.name + ".png")
    return relative


def _number(source: Path, where: str, key: str, value: Any) -> float:
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise input_error(source, f"{where}: {key}={value!r} is not a number") from None
    if not math.isfinite(number):
        raise input_error(source, f"{where}: {key}={value!r} is not finite")
    return number


def load_transforms(root: Path, cfg: DataConfig) -> Scene:
    """Cameras from `transforms.json`; images where its `file_path`s point (or their `images_N/` copies)."""
    source = root / "transforms.json"
    meta = read_json(source)
    if not isinstance(meta, dict):
        raise input_error(source, "expected a JSON object with a `frames` list")
    frames = meta.get("frames")
    if not isinstance(frames, list) or not frames:
        raise input_error(source, "has no frames", "it needs a non-empty `frames` list with file_path and transform_matrix")
    camera_model = str(meta.get("camera_model", "OPENCV"))
    if camera_model not in PINHOLE_MODELS:
        raise input_error(source, f"camera_model {camera_model} is not supported (supported: {', '.join(PINHOLE_MODELS)})")
    shared = {k: meta[k] for k in INTRINSIC_KEYS if k in meta}

    views = []
    for index, frame in enumerate(frames):
        where = f"frames[{index}]"
        if not isinstance(frame, dict) or "file_path" not in frame or "transform_matrix" not in frame:
            raise input_error(source, f"{where} lacks file_path or transform_matrix")
        relative = _frame_path(root, str(frame["file_path"]))
        if not keep_view(root / relative, cfg):
            continue
        c2w = np.asarray(frame["transform_matrix"], dtype=np.float64)
        if c2w.shape == (3, 4):
            c2w = np.vstack([c2w, [0.0, 0.0, 0.0, 1.0]])
        if c2w.shape != (4, 4) or not np.all(np.isfinite(c2w)):
            raise input_error(source, f"{where}: transform_matrix must be a finite 4x4 (or 3x4) matrix")
        intrinsics = {**shared, **{k: frame[k] for k in INTRINSIC_KEYS if k in frame}}
        number = {k: _number(source, where, k, v) for k, v in intrinsics.items()}
        if "w" in number and "h" in number:
            width, height = int(round(number["w"])), int(round(number["h"]))
        else:
            width, height = image_size(root / relative)
        if "fl_x" in number:
            fx = number["fl_x"]
        elif "camera_angle_x" in number:
            fx = 0.5 * width / math.tan(0.5 * number["camera_angle_x"])
        else:
            raise input_error(source, f"{where}: no focal length (fl_x or camera_angle_x)")
        if "fl_y" in number:
            fy = number["fl_y"]
        elif "camera_angle_y" in number and "fl_x" not in number:
            fy = 0.5 * height / math.tan(0.5 * number["camera_angle_y"])
        else:
            fy = fx
        cx = number.get("cx", width / 2)
        cy = number.get("cy", height / 2)
        distortion = np.array([number.get(k, 0.0) for k in ("k1", "k2", "p1", "p2", "k3")])
        has_distortion = bool(np.any(distortion))
        if relative.parts and relative.parts[0] == "images" and len(relative.parts) > 1:
            base, name = "images", str(PurePosixPath(*relative.parts[1:]))
        else:
            base, name = "", str(relative)
        views.append(
            View(
                name=name,
                base=base,
                K=np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]),
                model_size=(width, height),
                world_to_camera=opengl_c2w_to_opencv_w2c(c2w),
                group=f"intrinsics {width}x{height} f=({fx:.2f}, {fy:.2f}) c=({cx:.2f}, {cy:.2f})",
                source_model="OPENCV" if has_distortion else "PINHOLE",
                distortion=distortion if has_distortion else None,
            )
        )
    points = _read_point_cloud(root, meta.get("ply_file_path"))
    return assemble_scene(
        root,
        "transforms",
        views,
        cfg,
        source,
        points=None if points is None else points[0],
        point_colors=None if points is None else points[1],
    )


def _read_point_cloud(root: Path, ply_file_path: Optional[str]) -> Optional[tuple[np.ndarray, np.ndarray]]:
    """nerfstudio's `ply_file_path` points (x y z, red green blue), in the frame of the poses."""
    if not ply_file_path:
        return None
    from plyfile import PlyData

    path = root / ply_file_path
    if not path.is_file():
        raise input_error(path, "point cloud named by ply_file_path not found")
    try:
        vertex = PlyData.read(str(path))["vertex"]
        xyz = np.stack([vertex["x"], vertex["y"], vertex["z"]], axis=1).astype(np.float32)
        names = vertex.data.dtype.names or ()
        if all(c in names for c in ("red", "green", "blue")):
            rgb = np.stack([vertex["red"], vertex["green"], vertex["blue"]], axis=1).astype(np.uint8)
        else:
            rgb = np.full((len(xyz), 3), 128, dtype=np.uint8)
    except Exception as exc:  # plyfile raises PlyParseError, KeyError, ValueError on bad files
        raise input_error(path, f"not a readable point cloud PLY ({exc})") from None
    return xyz, rgb
