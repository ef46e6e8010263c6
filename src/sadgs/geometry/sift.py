"""SIFT features and verified matches in a COLMAP database (pycolmap, on the CPU): the part that triangulation
from known poses (`sadgs.geometry.triangulate`) and structure from motion (`sadgs.geometry.poses`) share.

Features are found on a grey copy of each image shrunk to a working size (longer side at most
`max_image_size`, never enlarged) and stored at the resolution of the database's camera; pairs are matched
from a list in chunks, so a progress bar moves while COLMAP matches and verifies them.
"""

from __future__ import annotations

import re
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Callable, Iterator, Optional, Sequence

import numpy as np

SEED = 0
"""COLMAP's RANSAC, triangulation and mapping seed: the same images give the same result."""
MATCH_CHUNK = 64
"""Pairs matched per pycolmap call, so the progress bar moves during matching."""

ImageSource = Callable[[int], np.ndarray]
"""The i-th image as (H, W, 3) uint8."""


@contextmanager
def quiet_colmap() -> Iterator[None]:
    """COLMAP logs every step to stderr; keep its errors only (our bars and reports say what happened)."""
    import pycolmap

    previous = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = 2
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = previous


def colmap_names(names: Sequence[str]) -> list[str]:
    """Image names for the database: COLMAP's pair lists are split at spaces, so whitespace becomes '_'
    (and, should that make two names equal, each is prefixed with its index)."""
    cleaned = [re.sub(r"\s", "_", name) for name in names]
    if len(set(cleaned)) < len(cleaned):
        cleaned = [f"{i:05d}_{name}" for i, name in enumerate(cleaned)]
    return cleaned


def working_size(width: int, height: int, max_image_size: int) -> tuple[int, int]:
    """The size SIFT sees: (width, height) shrunk so that the longer side is at most `max_image_size`."""
    scale = min(1.0, max_image_size / max(width, height))
    return max(1, round(width * scale)), max(1, round(height * scale))


def working_gray(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """A (H, W, 3) uint8 image as grey uint8 at `size` (box filter: every pixel counts once)."""
    from PIL import Image

    gray = Image.fromarray(image).convert("L")
    if gray.size != size:
        gray = gray.resize(size, Image.Resampling.BOX)
    return np.ascontiguousarray(np.asarray(gray, dtype=np.uint8))


def extract_features(database: Any, images: ImageSource, sizes: Sequence[tuple[int, int]], max_features: int,
                     bar: Any, stored_sizes: Optional[Sequence[tuple[int, int]]] = None) -> list[np.ndarray]:
    """SIFT on each image at its working size in `sizes`, written to `database` for image ids 1..n; returns the
    keypoint matrices (x, y, a11, a12, a21, a22) as stored. With `stored_sizes`, the keypoints are scaled from
    the working size to that size (the camera's: COLMAP's own extractor stores them so), else kept as found."""
    import pycolmap

    options = pycolmap.FeatureExtractionOptions()
    options.sift.max_num_features = max_features
    extractor = pycolmap.FeatureExtractor.create(options, pycolmap.Device.cpu)
    found: list[np.ndarray] = []
    for i, size in enumerate(sizes):
        keypoints, descriptors = extractor.extract_from_uint8_array(working_gray(images(i), size))
        keypoints = np.asarray(pycolmap.keypoints_to_matrix(keypoints), dtype=np.float32)
        if stored_sizes is not None and tuple(stored_sizes[i]) != tuple(size):
            sx, sy = stored_sizes[i][0] / size[0], stored_sizes[i][1] / size[1]
            keypoints = keypoints * np.array([sx, sy, sx, sy, sx, sy], dtype=np.float32)
        found.append(keypoints)
        database.write_keypoints(i + 1, keypoints)
        database.write_descriptors(i + 1, descriptors)
        bar.update(1)
        bar.set_postfix(features=int(np.mean([len(k) for k in found])), refresh=False)
    return found


def match_pairs(db_path: Path, names: Sequence[str], pairs: Sequence[tuple[int, int]], work: Path, bar: Any) -> int:
    """Match and verify the image pairs (indices into `names`, the database's names) with COLMAP's defaults,
    `MATCH_CHUNK` at a time; the list goes to `work/pairs.txt`. Returns the number of pairs whose matches a
    two-view geometry verified (COLMAP's own count of "verified" pairs includes those it rejected)."""
    import pycolmap

    matching = pycolmap.FeatureMatchingOptions()
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = SEED
    lines = [f"{names[a]} {names[b]}\n" for a, b in pairs]
    (work / "pairs.txt").write_text("".join(lines))
    chunk_path = work / "pairs_chunk.txt"
    for start in range(0, len(lines), MATCH_CHUNK):
        chunk_path.write_text("".join(lines[start : start + MATCH_CHUNK]))
        pycolmap.match_image_pairs(db_path, matching, pycolmap.ImportedPairingOptions(match_list_path=chunk_path),
                                   verification, device=pycolmap.Device.cpu)
        bar.update(min(MATCH_CHUNK, len(lines) - start))
    chunk_path.unlink(missing_ok=True)
    database = pycolmap.Database.open(db_path)
    try:
        _, geometries = database.read_two_view_geometries()
        return sum(len(geometry.inlier_matches) > 0 for geometry in geometries)
    finally:
        database.close()
