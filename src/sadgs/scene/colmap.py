"""COLMAP `sparse/0` (binary or text) via pycolmap.

Camera models: SIMPLE_PINHOLE and PINHOLE are used as they are. SIMPLE_RADIAL, RADIAL and OPENCV are
**undistorted to pinhole**: the camera keeps its fx, fy, cx, cy and size, its distortion is stored as OpenCV
(k1, k2, p1, p2, k3), and `load_image` resamples the photo through a remap computed once per camera
(bilinear, edge pixels repeated where the distorted frame does not cover the pinhole one). Keeping K and the
size, rather than cropping to the valid region as `colmap image_undistorter` does, keeps image names, sizes
and masks aligned with the photos; for the small distortions of phone captures the repeated border is a few
pixels. Other models (fisheye, FULL_OPENCV, ...) are refused with a one-line error: undistort with
`colmap image_undistorter` first.

`read_points3d` reads `points3D.bin|txt` alone, for LLFF captures whose COLMAP model lacks `images.bin`
(pycolmap only reads complete models).
"""

from __future__ import annotations

import struct
from pathlib import Path
from typing import Optional

import numpy as np

from sadgs.config import DataConfig
from sadgs.errors import input_error
from sadgs.scene.images import View, assemble_scene
from sadgs.scene.types import Scene

SUPPORTED_MODELS = ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV")


def find_sparse_dir(root: Path) -> Optional[Path]:
    """`sparse/0`, or `sparse` itself when it holds the model files directly."""
    for candidate in (root / "sparse" / "0", root / "sparse"):
        if any((candidate / f"cameras.{ext}").is_file() for ext in ("bin", "txt")):
            return candidate
    return None


def model_file(sparse: Path, stem: str) -> Path:
    """`<stem>.bin` if present, else `<stem>.txt` (for error messages and format detection)."""
    binary = sparse / f"{stem}.bin"
    return binary if binary.is_file() else sparse / f"{stem}.txt"


def has_complete_model(sparse: Path) -> bool:
    return all(model_file(sparse, stem).is_file() for stem in ("cameras", "images", "points3D"))


def intrinsics_from_colmap(model: str, params: np.ndarray, where: Path, camera_id: int) -> tuple[np.ndarray, Optional[np.ndarray]]:
    """Pinhole K and OpenCV (k1, k2, p1, p2, k3) distortion (None when there is none) of a COLMAP camera."""
    p = [float(x) for x in params]
    if model == "SIMPLE_PINHOLE":
        fx = fy = p[0]
        cx, cy = p[1], p[2]
        distortion = None
    elif model == "PINHOLE":
        fx, fy, cx, cy = p[:4]
        distortion = None
    elif model == "SIMPLE_RADIAL":
        fx = fy = p[0]
        cx, cy = p[1], p[2]
        distortion = np.array([p[3], 0.0, 0.0, 0.0, 0.0])
    elif model == "RADIAL":
        fx = fy = p[0]
        cx, cy = p[1], p[2]
        distortion = np.array([p[3], p[4], 0.0, 0.0, 0.0])
    elif model == "OPENCV":
        fx, fy, cx, cy = p[:4]
        distortion = np.array([p[4], p[5], p[6], p[7], 0.0])
    else:
        raise input_error(
            where,
            f"camera {camera_id} uses the unsupported model {model} (supported: {', '.join(SUPPORTED_MODELS)})",
            "undistort the images with `colmap image_undistorter` first",
        )
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    return K, distortion


def read_reconstruction(sparse: Path):
    """pycolmap.Reconstruction of a model folder; any read failure becomes a one-line error."""
    import pycolmap

    try:
        return pycolmap.Reconstruction(str(sparse))
    except Exception as exc:  # pycolmap raises ValueError, IndexError or RuntimeError on bad files
        message = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise input_error(sparse, f"cannot read the COLMAP model ({message})", "re-export it with COLMAP") from None


def load_colmap(root: Path, cfg: DataConfig) -> Scene:
    """Cameras, poses and sparse points of a COLMAP model; images from `images/` (or `images_N/`)."""
    sparse = find_sparse_dir(root)
    if sparse is None:
        raise input_error(root / "sparse" / "0", "no COLMAP model (cameras.bin or cameras.txt) found")
    if not has_complete_model(sparse):
        missing = [model_file(sparse, s).name for s in ("cameras", "images", "points3D") if not model_file(sparse, s).is_file()]
        raise input_error(sparse, f"incomplete COLMAP model: {', '.join(missing)} missing")
    rec = read_reconstruction(sparse)
    cameras_file = model_file(sparse, "cameras")
    intrinsics = {}
    for camera_id, cam in rec.cameras.items():
        intrinsics[camera_id] = (*intrinsics_from_colmap(cam.model.name, cam.params, cameras_file, camera_id), cam)
    views = []
    for image in rec.images.values():
        if not image.has_pose:
            continue
        K, distortion, cam = intrinsics[image.camera_id]
        w2c = np.eye(4)
        w2c[:3, :4] = image.cam_from_world().matrix()
        views.append(
            View(
                name=image.name,
                base="images",
                K=K,
                model_size=(int(cam.width), int(cam.height)),
                world_to_camera=w2c,
                group=f"COLMAP camera {image.camera_id}",
                source_model=cam.model.name,
                distortion=distortion,
            )
        )
    if rec.num_points3D():
        points = np.stack([p.xyz for p in rec.points3D.values()]).astype(np.float32)
        colors = np.stack([p.color for p in rec.points3D.values()]).astype(np.uint8)
    else:
        points = colors = None
    return assemble_scene(root, "colmap", views, cfg, source=model_file(sparse, "images"), points=points, point_colors=colors)


def read_points3d(sparse: Path) -> Optional[tuple[np.ndarray, np.ndarray]]:
    """(xyz float32 N×3, rgb uint8 N×3) from `points3D.bin` or `points3D.txt`, or None when neither exists."""
    path = model_file(sparse, "points3D")
    if not path.is_file():
        return None
    try:
        if path.suffix == ".bin":
            return _read_points3d_bin(path)
        return _read_points3d_txt(path)
    except (struct.error, ValueError, IndexError) as exc:
        raise input_error(path, f"corrupt COLMAP points file ({exc})", "re-export it with COLMAP") from None


def _read_points3d_bin(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """COLMAP binary layout: uint64 count; per point uint64 id, 3 double xyz, 3 uint8 rgb, double error,
    uint64 track length, then (int32 image id, int32 point2D index) per track element."""
    data = path.read_bytes()
    (count,) = struct.unpack_from("<Q", data, 0)
    offset = 8
    xyz = np.empty((count, 3), dtype=np.float64)
    rgb = np.empty((count, 3), dtype=np.uint8)
    record = struct.Struct("<Q3d3BdQ")
    for i in range(count):
        fields = record.unpack_from(data, offset)
        xyz[i] = fields[1:4]
        rgb[i] = fields[4:7]
        offset += record.size + 8 * fields[8]
    if offset != len(data):
        raise ValueError(f"{len(data) - offset} unexpected trailing bytes")
    return xyz.astype(np.float32), rgb


def _read_points3d_txt(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """COLMAP text layout: `ID X Y Z R G B ERROR TRACK[]` per line, `#` comments."""
    xyz, rgb = [], []
    for line in path.read_text().splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        fields = line.split()
        xyz.append([float(v) for v in fields[1:4]])
        rgb.append([int(v) for v in fields[4:7]])
    return np.asarray(xyz, dtype=np.float32).reshape(-1, 3), np.asarray(rgb, dtype=np.uint8).reshape(-1, 3)
