"""What `sadgs poses` reconstructs from: a folder of photos or a video, turned into frames on disk.

- A **folder**: the image files in it (or in its `images/` when it holds none itself), sorted by name; the
  name order is taken as the capture order. The images must share one size when they share one camera.
  The EXIF focal length (read with PIL) is the camera's prior.
- A **video** (any file; decoded with OpenCV's FFmpeg): its frames are cut into `frames` equal segments of
  consecutive frames and the sharpest frame of each is kept (the variance of the Laplacian, the usual focus
  measure: a blurred frame has weak second derivatives), so a frame smeared by motion gives way to a sharp
  neighbour. The kept frames are written as JPEG, named by their index in the video.

Too few images, mixed sizes and a file no decoder reads are one-line errors.
"""

from __future__ import annotations

import math
import os
import statistics
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Optional, Sequence

import numpy as np

from sadgs.config import PosesConfig
from sadgs.errors import input_error
from sadgs.geometry.sift import colmap_names
from sadgs.scene import has_poses
from sadgs.scene.images import image_size, list_images

MIN_IMAGES = 3
"""Structure from motion needs two images to start and a third to check them against."""
JPEG_QUALITY = 95
"""Quality of the video frames and undistorted images written as JPEG (near-lossless at a fifth of PNG's size)."""
SHARPNESS_WIDTH = 640
"""Frames are scored at most this wide: the measure only compares frames of one video, and decoding dominates."""

EXIF_IFD = 0x8769
FOCAL_LENGTH_35MM = 0xA405
FOCAL_LENGTH = 0x920A
FOCAL_PLANE_X_RESOLUTION = 0xA20E
FOCAL_PLANE_RESOLUTION_UNIT = 0xA210
PIXEL_X_DIMENSION = 0xA002
UNIT_MM = {2: 25.4, 3: 10.0, 4: 1.0, 5: 0.001}
"""EXIF FocalPlaneResolutionUnit codes (inch, cm, mm, µm) in millimetres; 2 (inch) when the tag is absent."""


@dataclass
class Frames:
    """The images to reconstruct, as files `folder / name` (the names are safe for COLMAP's pair lists)."""

    kind: Literal["images", "video"]
    source: Path
    folder: Path
    names: list[str]
    sizes: list[tuple[int, int]]
    """(width, height) per image."""
    focals: list[Optional[float]]
    """EXIF focal length in pixels per image, None where the file has none (always, for a video)."""
    report: dict[str, Any] = field(default_factory=dict)
    """A video's decoded and kept frames and their sharpness (empty for photos)."""


def image_folder(path: Path) -> Optional[Path]:
    """The folder whose image files are the capture: `path` itself, else its `images/`; None when neither has any."""
    for folder in (path, path / "images"):
        if folder.is_dir() and list_images(folder):
            return folder
    return None


def needs_poses(path: Path) -> bool:
    """Whether `sadgs run` must find the poses first: a video file, or a folder of photos without poses."""
    path = Path(path)
    if path.is_file():
        return True
    return path.is_dir() and not has_poses(path) and image_folder(path) is not None


def exif_focal_px(path: Path, width: int, height: int) -> Optional[float]:
    """The focal length in pixels at (width, height) from a photo's EXIF: the 35 mm equivalent (the focal length
    giving the same diagonal angle on a 36×24 mm frame), else the focal length in mm times the focal plane's
    pixels per mm (scaled from the EXIF image width to `width`); None without either."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            exif = im.getexif().get_ifd(EXIF_IFD)
    except (UnidentifiedImageError, OSError, ValueError, SyntaxError):
        return None
    f35 = _positive(exif.get(FOCAL_LENGTH_35MM))
    if f35 is not None:
        return f35 * math.hypot(width, height) / math.hypot(36.0, 24.0)
    focal_mm = _positive(exif.get(FOCAL_LENGTH))
    per_unit = _positive(exif.get(FOCAL_PLANE_X_RESOLUTION))
    unit_mm = UNIT_MM.get(exif.get(FOCAL_PLANE_RESOLUTION_UNIT, 2))
    if focal_mm is None or per_unit is None or unit_mm is None:
        return None
    exif_width = _positive(exif.get(PIXEL_X_DIMENSION)) or width
    return focal_mm * per_unit / unit_mm * width / exif_width


def _positive(value: Any) -> Optional[float]:
    """An EXIF number (int, float or rational) when positive, else None."""
    try:
        number = float(value)
    except (TypeError, ValueError, ZeroDivisionError):
        return None
    return number if math.isfinite(number) and number > 0 else None


def sharpness(gray: np.ndarray) -> float:
    """The variance of the Laplacian of a grey image: large for sharp detail, small for blur."""
    import cv2

    return float(cv2.Laplacian(gray, cv2.CV_64F).var())


def sharpest_per_segment(scores: Sequence[float], count: int) -> list[int]:
    """Indices of the frames to keep: the scores cut into `count` equal runs of consecutive frames, the
    best-scoring frame of each (ties: the earliest); every frame when there are no more than `count`."""
    n = len(scores)
    if n <= count:
        return list(range(n))
    bounds = [round(j * n / count) for j in range(count + 1)]
    return [start + int(np.argmax(scores[start:end])) for start, end in zip(bounds[:-1], bounds[1:])]


def read_frames(source: Path, cfg: PosesConfig, folder: Path, *, progress: bool = True) -> Frames:
    """The images of `source` (a folder of photos or a video) as files in `folder`: links to the photos, or
    the video's kept frames. Raises a one-line error for what structure from motion cannot start from."""
    source = Path(source)
    if source.is_file():
        return _video_frames(source, cfg, folder, progress)
    if not source.is_dir():
        raise input_error(source, "not found", "pass a folder of photos or a video file")
    photos = image_folder(source)
    if photos is None:
        raise input_error(source, "holds no images (in it or in images/)",
                          "pass a folder of photos (.jpg, .png, .tif, ...) or a video file")
    originals = list_images(photos)
    _require_enough(photos, len(originals), "images")
    sizes = [image_size(photos / name) for name in originals]
    if cfg.single_camera:
        for name, size in zip(originals, sizes):
            if size != sizes[0]:
                raise input_error(photos / name, f"is {size[0]}x{size[1]} but {originals[0]} is {sizes[0][0]}x{sizes[0][1]}: "
                                  "one shared camera needs one image size",
                                  "resize the photos to one size, or pass --poses.no-single-camera to give each its own camera")
    folder.mkdir(parents=True, exist_ok=True)
    names = colmap_names(originals)
    for original, name in zip(originals, names):
        (folder / name).symlink_to((photos / original).resolve())
    focals = [exif_focal_px(photos / name, *size) for name, size in zip(originals, sizes)]
    return Frames("images", source, folder, names, sizes, focals)


def _require_enough(where: Path, count: int, what: str) -> None:
    if count < MIN_IMAGES:
        raise input_error(where, f"{count} {what}; structure from motion needs at least {MIN_IMAGES}",
                          "add overlapping photos of the scene (each part seen from 3 or more places)")


def _open_video(path: Path) -> Any:
    """An OpenCV capture of `path` through FFmpeg, or a one-line error when no frame can be read."""
    os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")  # FFmpeg's own lines on stderr: our error says it
    import cv2

    capture = cv2.VideoCapture(str(path), cv2.CAP_FFMPEG)
    if not capture.isOpened():
        raise input_error(path, "cannot be decoded as a video (FFmpeg through OpenCV reads no frame of it)",
                          "check that the file is complete and a video, or pass a folder of its frames")
    return capture


def _video_frames(path: Path, cfg: PosesConfig, folder: Path, progress: bool) -> Frames:
    """Two passes over the video: score every frame, then write the sharpest of each segment."""
    import cv2
    from tqdm import tqdm

    capture = _open_video(path)
    estimate = int(capture.get(cv2.CAP_PROP_FRAME_COUNT)) or None
    scores: list[float] = []
    frame_size = (0, 0)
    with tqdm(total=estimate, desc="poses: scoring frames", unit="frame", disable=not progress,
              dynamic_ncols=True, mininterval=0.5) as bar:
        while True:
            ok, frame = capture.read()
            if not ok:
                break
            frame_size = (frame.shape[1], frame.shape[0])
            gray = cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
            if gray.shape[1] > SHARPNESS_WIDTH:
                gray = cv2.resize(gray, (SHARPNESS_WIDTH, round(gray.shape[0] * SHARPNESS_WIDTH / gray.shape[1])),
                                  interpolation=cv2.INTER_AREA)
            scores.append(sharpness(gray))
            bar.update(1)
    capture.release()
    if not scores:
        raise input_error(path, "cannot be decoded as a video (FFmpeg through OpenCV reads no frame of it)",
                          "check that the file is complete and a video, or pass a folder of its frames")
    _require_enough(path, len(scores), "decodable frames")
    kept = sharpest_per_segment(scores, cfg.frames)
    wanted = set(kept)
    digits = max(6, len(str(len(scores))))
    names = [f"frame_{index:0{digits}d}.jpg" for index in kept]
    folder.mkdir(parents=True, exist_ok=True)
    capture = _open_video(path)
    written = 0
    with tqdm(total=len(kept), desc="poses: writing frames", unit="frame", disable=not progress,
              dynamic_ncols=True, mininterval=0.5) as bar:
        for index in range(len(scores)):
            ok, frame = capture.read()
            if not ok:
                break
            if index in wanted:
                cv2.imwrite(str(folder / names[written]), frame, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
                written += 1
                bar.update(1)
    capture.release()
    if written < len(kept):
        raise input_error(path, f"decoded {len(scores)} frames on the first pass but only {index} on the second",
                          "the file is damaged: re-export the video")
    report = {"frames_decoded": len(scores), "frames_kept": len(kept),
              "median_sharpness_kept": round(statistics.median(scores[i] for i in kept), 2),
              "median_sharpness_all": round(statistics.median(scores), 2)}
    return Frames("video", path, folder, names, [frame_size] * len(kept), [None] * len(kept), report)
