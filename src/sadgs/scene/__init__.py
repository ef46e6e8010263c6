"""Scenes: one `Scene` type and loaders for COLMAP, LLFF and transforms.json captures.

`load_scene(path, data_cfg)` detects the format (or takes `data_cfg.format`): a complete COLMAP model in
`sparse/0` → COLMAP; `poses_bounds.npy` → LLFF (also when `sparse/0` lacks `images.bin`, as in the LLFF
release of fern); `transforms.json` → nerfstudio / instant-ngp. `load_image(camera)` returns the photo at
the camera's size, resized and undistorted as needed.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

from sadgs.config import DataConfig
from sadgs.errors import SadgsError, input_error
from sadgs.scene.images import load_image
from sadgs.scene.types import Camera, Scene

__all__ = ["Camera", "Scene", "detect_format", "has_poses", "load_image", "load_scene"]

FORMATS = ("colmap", "llff", "transforms")


def has_poses(root: Path) -> bool:
    """Whether a folder holds poses in a format sadgs reads (complete or not: the loader names what is missing)."""
    from sadgs.scene.colmap import find_sparse_dir

    root = Path(root)
    return (find_sparse_dir(root) is not None or (root / "poses_bounds.npy").is_file()
            or (root / "transforms.json").is_file())


def detect_format(root: Path) -> str:
    """`colmap`, `llff` or `transforms`, from the files present; a one-line error when none fits."""
    from sadgs.scene.colmap import find_sparse_dir, has_complete_model

    root = Path(root)
    if not root.is_dir():
        raise input_error(root, "scene folder not found")
    sparse = find_sparse_dir(root)
    if sparse is not None and has_complete_model(sparse):
        return "colmap"
    if (root / "poses_bounds.npy").is_file():
        return "llff"
    if (root / "transforms.json").is_file():
        return "transforms"
    if sparse is not None:
        return "colmap"  # an incomplete model: the COLMAP loader names the missing file
    raise input_error(
        root,
        "no poses found",
        "expected sparse/0 (COLMAP), poses_bounds.npy (LLFF) or transforms.json (nerfstudio / instant-ngp); "
        "`sadgs poses` finds them for a folder of photos or a video",
    )


def load_scene(path: Path | str, data_cfg: Optional[DataConfig] = None) -> Scene:
    """Read a capture: cameras sorted by name with K at the loaded resolution and OpenCV world-to-camera."""
    cfg = data_cfg or DataConfig()
    root = Path(path)
    if not root.is_dir():
        raise input_error(root, "scene folder not found")
    fmt = detect_format(root) if cfg.format == "auto" else cfg.format
    if fmt == "colmap":
        from sadgs.scene.colmap import load_colmap

        return load_colmap(root, cfg)
    if fmt == "llff":
        from sadgs.scene.llff import load_llff

        return load_llff(root, cfg)
    if fmt == "transforms":
        from sadgs.scene.transforms import load_transforms

        return load_transforms(root, cfg)
    raise SadgsError(f"data.format={fmt!r}: choose auto, {', '.join(FORMATS)}")
