"""Small captures for the priors tests: a ring of COLMAP cameras with Gaussian Grouping-style tracked masks."""

from __future__ import annotations

import socket
from pathlib import Path

import numpy as np
from helpers import scene_builders
from PIL import Image

BOXES = {3: (0.1, 0.1, 0.5, 0.6), 8: (0.6, 0.5, 0.9, 0.9)}
"""Track id → box (fractions of the image) of the small scene's two objects."""


def gg_masks(folder: Path, stems, size, boxes):
    """Gaussian Grouping-style 8-bit masks: each id a fixed box (fractions of the image) in every view."""
    folder.mkdir(parents=True, exist_ok=True)
    w, h = size
    for stem in stems:
        ids = np.zeros((h, w), dtype=np.uint8)
        for track_id, (x0, y0, x1, y1) in boxes.items():
            ids[int(y0 * h) : int(y1 * h), int(x0 * w) : int(x1 * w)] = track_id
        Image.fromarray(ids).save(folder / f"{stem}.png")


def small_capture(root: Path, n: int = 6, size: tuple[int, int] = (32, 24)) -> Path:
    """`n` views of `size` with object_mask/ (ids 3 and 8) and no descriptions."""
    root = scene_builders.pinhole_colmap_scene(root, n=n, size=size)
    gg_masks(root / "object_mask", [f"{i:03d}" for i in range(n)], size, BOXES)
    return root


def free_port() -> int:
    """A port on 127.0.0.1 that nothing listens on."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
