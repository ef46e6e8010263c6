"""A scene camera rendered at another resolution (evaluation at the label size, query images at 512 px)."""

from __future__ import annotations

import dataclasses

import numpy as np

from sadgs.scene.types import Camera


def camera_at_size(camera: Camera, height: int, width: int) -> Camera:
    """The camera rendered at another resolution: K scaled per axis (pixel centres stay at +0.5)."""
    if (camera.height, camera.width) == (height, width):
        return camera
    K = camera.K.astype(np.float64).copy()
    K[0] *= width / camera.width
    K[1] *= height / camera.height
    return dataclasses.replace(camera, K=K, width=int(width), height=int(height))


def camera_with_long_side(camera: Camera, long_side: int) -> Camera:
    """The camera at `long_side` pixels on its longer side (same aspect), or as it is when already larger."""
    scale = long_side / max(camera.width, camera.height)
    if scale <= 1.0:
        return camera
    return camera_at_size(camera, round(camera.height * scale), round(camera.width * scale))
