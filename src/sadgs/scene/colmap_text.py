"""The one writer of COLMAP's text model (`cameras.txt`, `images.txt`, `points3D.txt`); pycolmap reads it.

Conventions (COLMAP's): PINHOLE parameters `fx fy cx cy`; an image pose is the world → camera rotation as
a unit quaternion `qw qx qy qz` (qw >= 0) and translation `tx ty tz`; 2-D points are in pixels with the
centre of the top-left pixel at (0.5, 0.5); ids start at 1; a 2-D point without a 3-D point has id -1.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from sadgs.io import write_text
from sadgs.scene.types import Camera


def rotation_to_quaternion(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z), w >= 0, of a rotation matrix (Shepperd's method, stable for all angles)."""
    R = np.asarray(R, dtype=np.float64)
    trace = np.trace(R)
    if trace > 0:
        s = 2.0 * np.sqrt(trace + 1.0)
        q = np.array([0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s])
    else:
        i = int(np.argmax(np.diag(R)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(1.0 + R[i, i] - R[j, j] - R[k, k])
        q = np.empty(4)
        q[0] = (R[k, j] - R[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (R[j, i] + R[i, j]) / s
        q[1 + k] = (R[k, i] + R[i, k]) / s
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def write_colmap_text(
    directory: Path | str,
    cameras: Sequence[Camera],
    points: np.ndarray,
    colors: np.ndarray,
    tracks: Sequence[Sequence[tuple[int, float, float]]],
    errors: np.ndarray | None = None,
) -> None:
    """Write a COLMAP text model into `directory` (each file atomically).

    cameras: posed pinhole cameras (zero skew); cameras with equal intrinsics and size share one COLMAP camera.
    points: N×3 world points; colors: N×3 uint8; tracks: per point, its observations as
    (index into `cameras`, x, y) in pixels; errors: per-point reprojection error (default 0).
    """
    directory = Path(directory)
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    colors = np.asarray(colors).reshape(-1, 3)
    if len(colors) != len(points) or len(tracks) != len(points):
        raise ValueError("points, colors and tracks must have one entry per point")
    errors = np.zeros(len(points)) if errors is None else np.asarray(errors, dtype=np.float64)

    intrinsics: dict[tuple, int] = {}
    camera_of_image = []
    for cam in cameras:
        K = cam.K
        if abs(K[0, 1]) > 1e-12:
            raise ValueError(f"{cam.name}: COLMAP PINHOLE cameras have no skew")
        key = (cam.width, cam.height, float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))
        camera_of_image.append(intrinsics.setdefault(key, len(intrinsics) + 1))

    lines = ["# Camera list with one line of data per camera:", "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]", f"# Number of cameras: {len(intrinsics)}"]
    for (w, h, fx, fy, cx, cy), cam_id in intrinsics.items():
        lines.append(f"{cam_id} PINHOLE {w} {h} {fx!r} {fy!r} {cx!r} {cy!r}")
    write_text(directory / "cameras.txt", "\n".join(lines) + "\n")

    observations: list[list[tuple[float, float, int]]] = [[] for _ in cameras]
    point_tracks: list[list[tuple[int, int]]] = []
    for point_id, track in enumerate(tracks, start=1):
        elements = []
        for image_index, x, y in track:
            obs = observations[image_index]
            elements.append((image_index + 1, len(obs)))
            obs.append((float(x), float(y), point_id))
        point_tracks.append(elements)

    mean_obs = np.mean([len(o) for o in observations]) if cameras else 0.0
    lines = [
        "# Image list with two lines of data per image:",
        "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
        "#   POINTS2D[] as (X, Y, POINT3D_ID)",
        f"# Number of images: {len(cameras)}, mean observations per image: {mean_obs}",
    ]
    for index, cam in enumerate(cameras):
        q = rotation_to_quaternion(cam.world_to_camera[:3, :3])
        t = cam.world_to_camera[:3, 3]
        pose = " ".join(repr(float(v)) for v in (*q, *t))
        lines.append(f"{index + 1} {pose} {camera_of_image[index]} {cam.name}")
        lines.append(" ".join(f"{x!r} {y!r} {pid}" for x, y, pid in observations[index]))
    write_text(directory / "images.txt", "\n".join(lines) + "\n")

    mean_track = np.mean([len(t) for t in point_tracks]) if point_tracks else 0.0
    lines = [
        "# 3D point list with one line of data per point:",
        "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)",
        f"# Number of points: {len(points)}, mean track length: {mean_track}",
    ]
    for point_id, (xyz, rgb, err, track) in enumerate(zip(points, colors, errors, point_tracks), start=1):
        coords = " ".join(repr(float(v)) for v in xyz)
        colour = " ".join(str(int(c)) for c in rgb)
        elements = " ".join(f"{image_id} {idx}" for image_id, idx in track)
        lines.append(f"{point_id} {coords} {colour} {float(err)!r} {elements}")
    write_text(directory / "points3D.txt", "\n".join(lines) + "\n")
