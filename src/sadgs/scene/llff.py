"""LLFF `poses_bounds.npy`: one row per image (sorted by name) of a 3×5 matrix and the near/far bounds.

The 3×5 matrix is camera-to-world `[R | t | hwf]` whose rotation columns are the camera's
[down, right, back] axes (LLFF's `imgs2poses` reorders COLMAP's [right, down, forward] that way), in
COLMAP's world frame, so the model's `sparse/0/points3D` (when present) lies in the same frame. hwf is at
the resolution of the original photos and is scaled to the images actually read. LLFF ignores lens
distortion, and so does this loader: the cameras are pinholes with the principal point at the centre.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sadgs.config import DataConfig
from sadgs.errors import input_error
from sadgs.scene.colmap import find_sparse_dir, read_points3d
from sadgs.scene.images import View, assemble_scene, choose_image_folder, list_images
from sadgs.scene.types import Scene


def llff_to_opencv_c2w(pose: np.ndarray) -> np.ndarray:
    """4×4 OpenCV camera-to-world from LLFF's 3×4 [down, right, back | t]."""
    c2w = np.eye(4)
    c2w[:3, 0] = pose[:, 1]
    c2w[:3, 1] = pose[:, 0]
    c2w[:3, 2] = -pose[:, 2]
    c2w[:3, 3] = pose[:, 3]
    return c2w


def read_poses_bounds(path: Path) -> np.ndarray:
    """The N×17 array, or a one-line error."""
    if not path.is_file():
        raise input_error(path, "file not found")
    try:
        array = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:
        raise input_error(path, f"not a readable .npy file ({exc})", "regenerate it with LLFF's imgs2poses") from None
    if array.ndim != 2 or array.shape[1] != 17:
        raise input_error(path, f"has shape {array.shape}, expected (N, 17)", "regenerate it with LLFF's imgs2poses")
    if not np.all(np.isfinite(array)):
        raise input_error(path, "contains NaN or infinite values")
    return array.astype(np.float64)


def load_llff(root: Path, cfg: DataConfig) -> Scene:
    """LLFF poses with the images of `images/` or `images_N/` (sorted names, one row each)."""
    source = root / "poses_bounds.npy"
    poses_bounds = read_poses_bounds(source)
    folder, factor = choose_image_folder(root, "images", cfg.downscale)
    names = list_images(folder)
    if len(names) != len(poses_bounds):
        raise input_error(
            source,
            f"has {len(poses_bounds)} rows but {folder.name}/ holds {len(names)} images",
            "one row per image, in sorted name order: regenerate it or remove the extra images",
        )
    views = []
    for name, row in zip(names, poses_bounds):
        pose = row[:15].reshape(3, 5)
        height, width, focal = pose[:, 4]
        K = np.array([[focal, 0.0, width / 2], [0.0, focal, height / 2], [0.0, 0.0, 1.0]])
        views.append(
            View(
                name=name,
                base="images",
                K=K,
                model_size=(int(round(width)), int(round(height))),
                world_to_camera=np.linalg.inv(llff_to_opencv_c2w(pose[:, :4])),
                group=f"hwf {int(round(height))}x{int(round(width))}",
                depth_range=(float(row[15]), float(row[16])),
            )
        )
    sparse = find_sparse_dir(root)
    points = read_points3d(sparse) if sparse is not None else None
    return assemble_scene(
        root,
        "llff",
        views,
        cfg,
        source,
        points=None if points is None else points[0],
        point_colors=None if points is None else points[1],
        image_folders={"images": (folder, factor)},
    )
