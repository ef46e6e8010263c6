"""Cameras between sadgs (OpenCV world-to-camera, K) and viser (camera-to-world wxyz + position, vertical fov).

viser follows OpenCV too (+z forward, −y up), so a pose is the inverse of the world-to-camera matrix; the
scene's up direction is the training cameras' mean up vector, which is right for orbits and walk-throughs
alike (a capture is shot with the camera held upright).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from sadgs.scene.types import Camera


@dataclass(frozen=True)
class View:
    """Where the browser's camera stands: position, the point it orbits, the up direction, vertical fov (rad)."""

    position: np.ndarray
    look_at: np.ndarray
    up: np.ndarray
    fov: float


def camera_to_world(camera: Camera) -> np.ndarray:
    """4×4 camera-to-world of an OpenCV camera."""
    return np.linalg.inv(np.asarray(camera.world_to_camera, np.float64))


def pose(camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """(wxyz, position) of a camera in viser's convention."""
    from scipy.spatial.transform import Rotation

    c2w = camera_to_world(camera)
    x, y, z, w = Rotation.from_matrix(c2w[:3, :3]).as_quat()
    return np.array([w, x, y, z]), c2w[:3, 3].copy()


def vertical_fov(camera: Camera) -> float:
    """The camera's vertical field of view in radians."""
    return 2.0 * math.atan(0.5 * camera.height / float(camera.K[1, 1]))


def up_direction(cameras: Sequence[Camera]) -> np.ndarray:
    """Unit mean of the cameras' up vectors (−y of each camera in the world); +z when they cancel out."""
    ups = np.stack([-camera_to_world(c)[:3, 1] for c in cameras]) if cameras else np.zeros((1, 3))
    mean = ups.mean(axis=0)
    norm = float(np.linalg.norm(mean))
    return mean / norm if norm > 1e-6 else np.array([0.0, 0.0, 1.0])


def scene_centre(centers: np.ndarray, eligible: np.ndarray) -> np.ndarray:
    """Median of the visible Gaussians' means: robust to the floaters far from the scene."""
    shown = centers[eligible] if eligible.any() else centers
    return np.median(shown, axis=0).astype(np.float64) if len(shown) else np.zeros(3)


def view_from(camera: Camera, centre: np.ndarray, up: np.ndarray) -> View:
    """Stand where a training camera stood and look along its axis, orbiting the point level with `centre`."""
    c2w = camera_to_world(camera)
    position, forward = c2w[:3, 3], c2w[:3, 2]
    distance = max(float((centre - position) @ forward), 1e-3 * max(float(np.linalg.norm(centre - position)), 1.0))
    return View(position=position.copy(), look_at=position + forward * distance, up=up, fov=vertical_fov(camera))


PULL_BACK = 1.5
"""The first view stands this much farther from the centre than the first training camera: the capture's
framing with a margin, and outside that camera's frustum."""


def initial_view(cameras: Sequence[Camera], centers: np.ndarray, eligible: np.ndarray) -> View:
    """The first training camera's direction, pulled back, looking at the scene's centre."""
    centre = scene_centre(centers, eligible)
    up = up_direction(cameras)
    train = [c for c in cameras if c.split == "train"] or list(cameras)
    if not train:
        return View(position=centre + 3.0 * up + np.array([3.0, 0.0, 0.0]), look_at=centre, up=up, fov=math.radians(60))
    position = centre + PULL_BACK * (camera_to_world(train[0])[:3, 3] - centre)
    return View(position=position, look_at=centre, up=up, fov=vertical_fov(train[0]))


def browser_camera(wxyz: np.ndarray, position: np.ndarray, fov: float, aspect: float, width: int,
                   name: str = "viewer") -> Camera:
    """A sadgs `Camera` that sees what the browser sees (pose, vertical fov, aspect) at `width` pixels."""
    from scipy.spatial.transform import Rotation

    w, x, y, z = (float(v) for v in wxyz)
    height = max(1, int(round(width / max(aspect, 1e-6))))
    c2w = np.eye(4)
    c2w[:3, :3] = Rotation.from_quat([x, y, z, w]).as_matrix()
    c2w[:3, 3] = np.asarray(position, np.float64)
    focal = 0.5 * height / math.tan(0.5 * fov)
    K = np.array([[focal, 0.0, width / 2.0], [0.0, focal, height / 2.0], [0.0, 0.0, 1.0]])
    return Camera(name=name, K=K, world_to_camera=np.linalg.inv(c2w), width=width, height=height, image_path=Path(name))


def project(camera: Camera, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(pixel xy (N, 2), depth z (N,)) of world points in a camera (pixel centres at +0.5)."""
    w2c = np.asarray(camera.world_to_camera, np.float64)
    cam = points.astype(np.float64) @ w2c[:3, :3].T + w2c[:3, 3]
    z = cam[:, 2]
    uv = cam @ np.asarray(camera.K, np.float64).T
    return uv[:, :2] / np.where(np.abs(z) > 1e-9, z, 1e-9)[:, None], z
