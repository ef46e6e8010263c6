"""Cameras on a hemispherical orbit and the per-view ray casting: RGB, instance ids and z-depth."""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sadgs.synthetic.geometry import Primitive, cast_rays, matmul
from sadgs.synthetic.shading import shade
from sadgs.synthetic.spec import SceneSpec
from sadgs.scene.types import Camera


def frame_name(index: int) -> str:
    """Image name of the index-th view (0-based); sorted names = trajectory order, LERF numbering from 1."""
    return f"frame_{index + 1:05d}.png"


def look_at(center: np.ndarray, target: np.ndarray) -> np.ndarray:
    """4×4 world → camera (OpenCV axes: x right, y down, z forward) with world +z up."""
    forward = target - center
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, np.array([0.0, 0.0, 1.0]))
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    rot = np.stack([right, down, forward])  # rows: camera axes in world coordinates
    w2c = np.eye(4)
    w2c[:3, :3] = rot
    w2c[:3, 3] = -rot @ center
    return w2c


def orbit_cameras(spec: SceneSpec, images_dir: Path) -> list[Camera]:
    """`views` cameras in trajectory order; the elevation swings sinusoidally inside its range."""
    orbit, img = spec.orbit, spec.image
    n = orbit.views
    fx = img.width / (2.0 * np.tan(np.radians(img.fov_x_deg) / 2.0))
    K = np.array([[fx, 0.0, img.width / 2.0], [0.0, fx, img.height / 2.0], [0.0, 0.0, 1.0]])
    target = np.asarray(orbit.look_at, dtype=np.float64)
    lo, hi = orbit.elevation_deg
    cameras = []
    for i in range(n):
        s = i / n
        azimuth = np.radians(orbit.azimuth_start_deg + 360.0 * orbit.turns * s)
        elevation = np.radians(0.5 * (lo + hi) + 0.5 * (hi - lo) * np.sin(2.0 * np.pi * orbit.elevation_cycles * s))
        offset = orbit.radius * np.array([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)])
        name = frame_name(i)
        cameras.append(Camera(name=name, K=K.copy(), world_to_camera=look_at(target + offset, target), width=img.width, height=img.height, image_path=images_dir / name))
    return cameras


@functools.lru_cache(maxsize=4)
def _camera_rays(K: tuple[float, ...], width: int, height: int, supersample: int) -> tuple[np.ndarray, np.ndarray]:
    """Unit ray directions in camera axes and their z components (the same for every view of a scene)."""
    fx, cx, fy, cy = K
    offsets = (np.arange(supersample) + 0.5) / supersample
    ys = (np.arange(height)[:, None] + offsets[None, :]).reshape(-1)
    xs = (np.arange(width)[:, None] + offsets[None, :]).reshape(-1)
    u, v = np.meshgrid(xs, ys)
    cam = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)], axis=-1).reshape(-1, 3)
    norm = np.linalg.norm(cam, axis=1)
    return cam / norm[:, None], 1.0 / norm


def pixel_rays(camera: Camera, supersample: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit world-space ray directions for an s×s grid inside every pixel (s = 1: the pixel centre, +0.5),
    the camera centre, and each ray's z component in camera axes (turns ray distance into z-depth).
    The rays form a row-major grid of (height·s) × (width·s) sub-pixels."""
    K = camera.K
    cam, z_of_t = _camera_rays((K[0, 0], K[0, 2], K[1, 1], K[1, 2]), camera.width, camera.height, supersample)
    R = camera.world_to_camera[:3, :3]
    return matmul(cam, R), camera.center, z_of_t  # camera → world: R^T · d, as row vectors


def screen_rects(primitives: list[Primitive], camera: Camera, supersample: int) -> list[tuple[int, int, int, int]]:
    """Per primitive, a conservative sub-pixel rectangle (row0, row1, col0, col1) that holds every ray that
    can hit it: the projection of its bounding sphere's bounding cube (the whole grid if that cube reaches
    behind the camera)."""
    s = supersample
    rows, cols = camera.height * s, camera.width * s
    R, t, K = camera.world_to_camera[:3, :3], camera.world_to_camera[:3, 3], camera.K
    corners = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T
    out = []
    for prim in primitives:
        box = R @ prim.center + t + prim.bound_radius * corners
        if box[:, 2].min() <= 1e-6:
            out.append((0, rows, 0, cols))
            continue
        u = (K[0, 0] * box[:, 0] / box[:, 2] + K[0, 2]) * s
        v = (K[1, 1] * box[:, 1] / box[:, 2] + K[1, 2]) * s
        c0, c1 = max(int(np.floor(u.min())) - 1, 0), min(int(np.ceil(u.max())) + 1, cols)
        r0, r1 = max(int(np.floor(v.min())) - 1, 0), min(int(np.ceil(v.max())) + 1, rows)
        out.append((r0, max(r1, r0), c0, max(c1, c0)))
    return out


BAND_RAYS = 8192
"""Rays per band: numpy temporaries of this size stay in cache, which is several times faster than
casting a whole supersampled view at once."""


def cast_and_shade(spec: SceneSpec, primitives: list[Primitive], camera: Camera, supersample: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Ray distance, primitive index, shaded colour and z-per-distance of every sub-pixel ray, in bands of rows."""
    dirs, origin, z_of_t = pixel_rays(camera, supersample)
    rows, cols = camera.height * supersample, camera.width * supersample
    rects = screen_rects(primitives, camera, supersample)
    t_all = np.empty(rows * cols)
    prim_all = np.empty(rows * cols, dtype=np.int64)
    rgb_all = np.empty((rows * cols, 3))
    band = max(1, BAND_RAYS // cols)
    for b0 in range(0, rows, band):
        b1 = min(b0 + band, rows)
        candidates = []
        for r0, r1, c0, c1 in rects:
            lo, hi = max(r0, b0), min(r1, b1)
            if lo >= hi or c0 >= c1:
                candidates.append(np.empty(0, dtype=np.int64))
            else:
                candidates.append(((np.arange(lo, hi) - b0)[:, None] * cols + np.arange(c0, c1)[None, :]).reshape(-1))
        sl = slice(b0 * cols, b1 * cols)
        hits = cast_rays(primitives, origin, dirs[sl], candidates)
        t_all[sl], prim_all[sl] = hits.t, hits.primitive
        rgb_all[sl] = shade(spec, primitives, hits, origin, dirs[sl])
    return t_all, prim_all, rgb_all, z_of_t


@dataclass
class ViewRender:
    rgb: np.ndarray
    """H×W×3 float in [0, 1], mean of the supersampled rays."""
    ids: np.ndarray
    """H×W int32 object id at the pixel centre (0 = table or sky)."""
    depth: np.ndarray
    """H×W float32 z-depth at the pixel centre (camera z, metres); inf where the ray escapes (sky)."""
    points: np.ndarray
    """H×W×3 world point at the pixel centre (inf where sky)."""
    center_rgb: np.ndarray
    """H×W×3 shaded colour at the pixel centre (the colour of `points`)."""


def render_view(spec: SceneSpec, primitives: list[Primitive], camera: Camera) -> ViewRender:
    """Ray-cast one view: supersampled RGB, and exact ids / depth / surface points at the pixel centres."""
    object_of = np.array([p.object_id for p in primitives] + [0])  # index -1 → 0 (sky)
    h, w, s = camera.height, camera.width, spec.image.supersample
    t, prim, shaded, z_of_t = cast_and_shade(spec, primitives, camera, s)
    rgb = shaded.reshape(h, s, w, s, 3).mean(axis=(1, 3))
    if s % 2 == 1:  # the middle sub-sample of an odd grid is the pixel centre
        def centre(a: np.ndarray) -> np.ndarray:
            return a.reshape(h, s, w, s, *a.shape[1:])[:, s // 2, :, s // 2].reshape(h * w, *a.shape[1:])

        t_c, prim_c, rgb_c, z_c = centre(t), centre(prim), centre(shaded), centre(z_of_t)
    else:
        t_c, prim_c, rgb_c, z_c = cast_and_shade(spec, primitives, camera, 1)
    dirs_c, origin, _ = pixel_rays(camera, 1)  # cached: the same directions as the centre sub-samples
    ids = object_of[prim_c].reshape(h, w).astype(np.int32)
    with np.errstate(invalid="ignore"):
        points = origin + t_c[:, None] * dirs_c
    depth = (t_c * z_c).astype(np.float32).reshape(h, w)
    return ViewRender(rgb, ids, depth, points.reshape(h, w, 3), rgb_c.reshape(h, w, 3))
