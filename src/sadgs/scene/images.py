"""Image files of a scene: which folder to read (`images` or `images_N`), header checks, and `load_image`.

Every loader hands its views to `assemble_scene`, so the folder choice, the size checks, the K scaling, the
split and the scene's centre/extent are the same for COLMAP, LLFF and transforms.json.

Resolution rule for `downscale = N`: `images_N/` is used when it holds every listed image; otherwise the
finest folder present (`images/`, else the smallest `images_M/`) is resized in memory to
(round(w·M/N), round(h·M/N)). A folder coarser than asked (M > N, e.g. fern ships only `images_8/`) is used
at its own size: images are never upsampled. K is scaled by the ratio of the loaded size to the size the
poses' intrinsics refer to, separately in x and y.
"""

from __future__ import annotations

import functools
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from sadgs.config import DataConfig
from sadgs.errors import SadgsError, first_line, input_error
from sadgs.scene.types import Camera, Scene

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp")
ASPECT_TOLERANCE = 0.02
"""Relative difference allowed between an image's aspect and the aspect the intrinsics refer to; rounding in
`images_N` folders stays far below it, a portrait/landscape swap or a crop does not."""


@dataclass
class View:
    """One posed image as a loader reads it, before folder choice and resizing."""

    name: str
    """Path relative to the image folder `base` (the camera's name)."""
    base: str
    """Image folder relative to the scene root (`images`, or `` for paths relative to the root)."""
    K: np.ndarray
    """3×3 pinhole intrinsics at `model_size`."""
    model_size: tuple[int, int]
    """(width, height) the intrinsics refer to."""
    world_to_camera: np.ndarray
    group: str
    """Views of one physical camera (COLMAP camera id, LLFF hwf, transforms intrinsics): they must share a size."""
    source_model: str = "PINHOLE"
    distortion: Optional[np.ndarray] = None
    depth_range: Optional[tuple[float, float]] = None


def list_images(folder: Path) -> list[str]:
    """Image file names in a folder, sorted (the order LLFF's poses_bounds.npy rows follow)."""
    return sorted(p.name for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)


def _downscaled_folders(root: Path, base: str) -> list[tuple[Path, int]]:
    """Existing `<base>_M` folders with their factor M, finest first."""
    if not base:
        return []
    pattern = re.compile(rf"^{re.escape(base)}_(\d+)$")
    found = []
    for p in root.iterdir() if root.is_dir() else []:
        m = pattern.match(p.name)
        if m and p.is_dir() and int(m.group(1)) > 1:
            found.append((p, int(m.group(1))))
    return sorted(found, key=lambda item: item[1])


def choose_image_folder(root: Path, base: str, downscale: int, names: Optional[Sequence[str]] = None) -> tuple[Path, int]:
    """The folder to read and its nominal factor M (1 for `base` itself); see the module docstring.

    With `names`, a folder is taken only if it holds all of them (LLFF's `images_8` of fern renames the
    originals, so a COLMAP model's names may exist only in `images/`)."""
    candidates: list[tuple[Path, int]] = []
    scaled = _downscaled_folders(root, base)
    if downscale > 1:
        candidates += [(p, m) for p, m in scaled if m == downscale]
    candidates.append((root / base if base else root, 1))
    candidates += [(p, m) for p, m in scaled if m != downscale]
    existing = [(p, m) for p, m in candidates if p.is_dir()]
    if not existing:
        raise input_error(root / base, "image folder not found", "put the photos in images/ next to the poses")
    if names is not None:
        for folder, factor in existing:
            if all((folder / n).is_file() for n in names):
                return folder, factor
        base_folder = [(p, m) for p, m in existing if m == 1]
        return (base_folder or existing)[0]
    return existing[0]


def image_size(path: Path) -> tuple[int, int]:
    """(width, height) from the file header; a missing or unreadable file is a one-line error."""
    from PIL import Image, UnidentifiedImageError

    if not path.is_file():
        raise input_error(path, "image listed by the poses is absent", "restore it or pass --data.missing-images skip")
    try:
        with Image.open(path) as im:
            return im.size
    except (UnidentifiedImageError, OSError, ValueError) as exc:
        raise input_error(path, f"not a readable image ({first_line(exc)})", "re-export or remove it") from None


def verify_image(path: Path) -> None:
    """Cheap integrity check of an image file (PIL's verify: header and, for PNG, chunk checksums)."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            im.verify()
    except (UnidentifiedImageError, OSError, ValueError, SyntaxError) as exc:
        raise input_error(path, f"corrupt image ({first_line(exc)})", "re-export or remove it") from None


def keep_view(path: Path, cfg: DataConfig) -> bool:
    """True when the image exists; False (skip) or a one-line error when it does not, as the config says."""
    if path.is_file():
        return True
    if cfg.missing_images == "skip":
        return False
    raise input_error(path, "image listed by the poses is absent", "restore it or pass --data.missing-images skip")


def _loaded_size(real: tuple[int, int], factor: int, downscale: int) -> tuple[int, int]:
    if factor >= downscale:
        return real
    ratio = factor / downscale
    return max(1, round(real[0] * ratio)), max(1, round(real[1] * ratio))


def assign_splits(names: Sequence[str], cfg: DataConfig, source: Path) -> list[str]:
    """Split per name-sorted position: `test_list` (names or stems) if given, else every `test_every`-th is test."""
    if cfg.test_list is not None:
        wanted = set(cfg.test_list)
        known = set(names) | {Path(n).stem for n in names}
        unknown = sorted(wanted - known)
        if unknown:
            raise input_error(source, f"test_list names {unknown[:3]} match no image", "use image names or stems")
        return ["test" if (n in wanted or Path(n).stem in wanted) else "train" for n in names]
    if cfg.test_every < 0:
        raise SadgsError(f"data.test_every={cfg.test_every}: must be >= 0 (0 = no test views)")
    return ["test" if cfg.test_every and i % cfg.test_every == 0 else "train" for i in range(len(names))]


def camera_normalization(cameras: Sequence[Camera]) -> tuple[np.ndarray, float]:
    """3DGS's scene normalisation: mean of the camera centres and 1.1 × the largest distance to it."""
    centres = np.stack([c.center for c in cameras])
    centre = centres.mean(axis=0)
    radius = float(np.linalg.norm(centres - centre, axis=1).max()) * 1.1
    return centre, (radius if radius > 0 else 1.0)


def assemble_scene(
    root: Path,
    format: str,
    views: Sequence[View],
    cfg: DataConfig,
    source: Path,
    points: Optional[np.ndarray] = None,
    point_colors: Optional[np.ndarray] = None,
    image_folders: Optional[dict[str, tuple[Path, int]]] = None,
) -> Scene:
    """Pick the image folder, check every header, scale K, split, and compute the centre/extent.

    `image_folders` (base → (folder, factor)) fixes the folders when the loader had to choose them first
    (LLFF lists the folder to know its images)."""
    if cfg.downscale < 1:
        raise SadgsError(f"data.downscale={cfg.downscale}: must be a positive integer")
    if not views:
        raise input_error(source, "lists no posed images")
    views = sorted(views, key=lambda v: v.name)
    folders: dict[str, tuple[Path, int]] = dict(image_folders or {})
    for base in sorted({v.base for v in views} - set(folders)):
        names = [v.name for v in views if v.base == base]
        folders[base] = choose_image_folder(root, base, cfg.downscale, names)

    kept: list[tuple[View, Path, tuple[int, int], int]] = []
    for view in views:
        folder, factor = folders[view.base]
        path = folder / view.name
        if not keep_view(path, cfg):
            continue
        kept.append((view, path, image_size(path), factor))
    if not kept:
        raise input_error(source, "none of the listed images exists")

    first_of_group: dict[str, tuple[str, tuple[int, int]]] = {}
    for view, path, real, _ in kept:
        first = first_of_group.setdefault(view.group, (view.name, real))
        if first[1] != real:
            raise input_error(
                path,
                f"is {real[0]}x{real[1]} but {first[0]} of the same camera ({view.group}) is {first[1][0]}x{first[1][1]}",
                "mixed image sizes under one camera: give each size its own camera or resize the images",
            )

    splits = assign_splits([v.name for v, *_ in kept], cfg, source)
    cameras = []
    for (view, path, real, factor), split in zip(kept, splits):
        model_w, model_h = view.model_size
        if abs(real[0] / model_w - real[1] / model_h) > ASPECT_TOLERANCE * max(real[0] / model_w, real[1] / model_h):
            raise input_error(
                path,
                f"is {real[0]}x{real[1]}, which does not match the {model_w}x{model_h} of its intrinsics ({view.group})",
                "the images must be the posed photos or uniformly resized copies of them",
            )
        width, height = _loaded_size(real, factor, cfg.downscale)
        K = view.K.astype(np.float64).copy()
        K[0, :] *= width / model_w
        K[1, :] *= height / model_h
        distortion = view.distortion
        if distortion is not None and not np.any(distortion):
            distortion = None
        cameras.append(
            Camera(
                name=view.name,
                K=K,
                world_to_camera=np.asarray(view.world_to_camera, dtype=np.float64),
                width=width,
                height=height,
                image_path=path,
                split=split,  # type: ignore[arg-type]
                distortion=None if distortion is None else np.asarray(distortion, dtype=np.float64),
                depth_range=view.depth_range,
                source_model=view.source_model,
            )
        )
    train = [c for c in cameras if c.split == "train"] or cameras
    centre, extent = camera_normalization(train)
    return Scene(
        root=root,
        format=format,
        cameras=cameras,
        points=None if points is None else np.asarray(points, dtype=np.float32),
        point_colors=None if point_colors is None else np.asarray(point_colors, dtype=np.uint8),
        center=centre,
        extent=extent,
    )


def load_image(camera: Camera) -> np.ndarray:
    """The camera's photo as float32 H×W×3 in [0, 1] at camera.width×height, resized (Lanczos) and
    undistorted as needed. Grey images are repeated to RGB; an alpha channel is dropped."""
    from PIL import Image, UnidentifiedImageError

    path = Path(camera.image_path)
    if not path.is_file():
        raise input_error(path, "image not found", "restore it or reload the scene")
    try:
        with Image.open(path) as im:
            rgb = im.convert("RGB")
            if rgb.size != (camera.width, camera.height):
                rgb = rgb.resize((camera.width, camera.height), Image.Resampling.LANCZOS)
            array = np.asarray(rgb, dtype=np.float32) / 255.0
    except (UnidentifiedImageError, OSError, ValueError, SyntaxError) as exc:
        raise input_error(path, f"cannot decode image ({first_line(exc)})", "re-export or remove it") from None
    if camera.distortion is not None:
        array = undistort(array, camera.K, camera.distortion)
    return np.clip(array, 0.0, 1.0).astype(np.float32, copy=False)


def undistort(image: np.ndarray, K: np.ndarray, distortion: np.ndarray) -> np.ndarray:
    """Resample a distorted H×W×C image into the pinhole image with the same K (bilinear, edge-clamped)."""
    h, w = image.shape[:2]
    x0, y0, wx, wy = _undistort_map(w, h, tuple(np.asarray(K, dtype=np.float64).ravel()), tuple(np.asarray(distortion, dtype=np.float64).ravel()))
    x1 = np.minimum(x0 + 1, w - 1)
    y1 = np.minimum(y0 + 1, h - 1)
    wx = wx[..., None]
    wy = wy[..., None]
    top = image[y0, x0] * (1 - wx) + image[y0, x1] * wx
    bottom = image[y1, x0] * (1 - wx) + image[y1, x1] * wx
    return (top * (1 - wy) + bottom * wy).astype(np.float32)


@functools.lru_cache(maxsize=8)
def _undistort_map(w: int, h: int, K: tuple, distortion: tuple) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per output pixel the source pixel (integer corner and bilinear weights), computed once per camera.

    Output pixel centre (u+0.5, v+0.5) → normalised pinhole (x, y) → OpenCV distortion → source pixel."""
    fx, _, cx, _, fy, cy = K[0], K[1], K[2], K[3], K[4], K[5]
    k1, k2, p1, p2, k3 = (list(distortion) + [0.0] * 5)[:5]
    u, v = np.meshgrid(np.arange(w, dtype=np.float64) + 0.5, np.arange(h, dtype=np.float64) + 0.5)
    x = (u - cx) / fx
    y = (v - cy) / fy
    r2 = x * x + y * y
    radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    us = np.clip(fx * xd + cx - 0.5, 0, w - 1)
    vs = np.clip(fy * yd + cy - 0.5, 0, h - 1)
    x0 = np.floor(us).astype(np.int32)
    y0 = np.floor(vs).astype(np.int32)
    return x0, y0, (us - x0).astype(np.float32), (vs - y0).astype(np.float32)
