"""Tiny synthetic captures for the scene tests: COLMAP text models, LLFF poses_bounds.npy, transforms.json."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Sequence

import numpy as np
from PIL import Image


def look_at_w2c(centre: np.ndarray, target: np.ndarray = np.zeros(3)) -> np.ndarray:
    """OpenCV world-to-camera of a camera at `centre` looking at `target` with world −y roughly up."""
    forward = target - centre
    forward = forward / np.linalg.norm(forward)
    right = np.cross(forward, [0.0, -1.0, 0.0])
    right = right / np.linalg.norm(right)
    down = np.cross(forward, right)
    R = np.stack([right, down, forward])  # rows: camera axes in world
    w2c = np.eye(4)
    w2c[:3, :3] = R
    w2c[:3, 3] = -R @ centre
    return w2c


def ring_poses(n: int, radius: float = 4.0) -> list[np.ndarray]:
    angles = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return [look_at_w2c(np.array([radius * np.sin(a), -1.0, -radius * np.cos(a)])) for a in angles]


def write_images(folder: Path, names: Sequence[str], size: tuple[int, int], seed: int = 0) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    for name in names:
        pixels = rng.integers(0, 256, size=(size[1], size[0], 3), dtype=np.uint8)
        Image.fromarray(pixels).save(folder / name)


def rotation_to_quat_wxyz(R: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(R).as_quat()
    return np.array([w, x, y, z])


def write_colmap_text(
    root: Path,
    cameras: Sequence[tuple[int, str, int, int, Sequence[float]]],
    images: Sequence[tuple[str, int, np.ndarray]],
    points: np.ndarray | None = None,
) -> Path:
    """`root/sparse/0/{cameras,images,points3D}.txt`: cameras (id, model, w, h, params), images (name,
    camera id, w2c), points N×3 (grey, no tracks)."""
    sparse = root / "sparse" / "0"
    sparse.mkdir(parents=True, exist_ok=True)
    lines = [f"{cid} {model} {w} {h} {' '.join(repr(float(p)) for p in params)}" for cid, model, w, h, params in cameras]
    (sparse / "cameras.txt").write_text("# camera list\n" + "\n".join(lines) + "\n")
    rows = []
    for image_id, (name, camera_id, w2c) in enumerate(images, start=1):
        q = rotation_to_quat_wxyz(w2c[:3, :3])
        t = w2c[:3, 3]
        rows.append(f"{image_id} {' '.join(map(repr, q.tolist()))} {' '.join(map(repr, t.tolist()))} {camera_id} {name}")
        rows.append("")
    (sparse / "images.txt").write_text("# image list\n" + "\n".join(rows) + "\n")
    point_lines = []
    for i, p in enumerate(points if points is not None else np.zeros((0, 3)), start=1):
        point_lines.append(f"{i} {float(p[0])!r} {float(p[1])!r} {float(p[2])!r} 128 128 128 0.5")
    (sparse / "points3D.txt").write_text("# points\n" + "\n".join(point_lines) + ("\n" if point_lines else ""))
    return sparse


def pinhole_colmap_scene(
    root: Path, n: int = 4, size: tuple[int, int] = (32, 24), model: str = "PINHOLE", params: Sequence[float] | None = None
) -> Path:
    """A ring of `n` cameras sharing one camera model, with random images and a few points near the origin."""
    w, h = size
    params = params if params is not None else [30.0, 30.0, w / 2, h / 2]
    names = [f"{i:03d}.png" for i in range(n)]
    write_images(root / "images", names, size)
    points = np.random.default_rng(1).normal(scale=0.3, size=(50, 3))
    write_colmap_text(root, [(1, model, w, h, params)], [(name, 1, w2c) for name, w2c in zip(names, ring_poses(n))], points)
    return root


def write_llff(root: Path, w2cs: Sequence[np.ndarray], hwf: tuple[float, float, float], bounds=(0.5, 10.0)) -> Path:
    """poses_bounds.npy from OpenCV world-to-camera matrices (LLFF [down, right, back] columns)."""
    rows = []
    for w2c in w2cs:
        c2w = np.linalg.inv(w2c)
        pose = np.stack([c2w[:3, 1], c2w[:3, 0], -c2w[:3, 2], c2w[:3, 3], np.array(hwf)], axis=1)
        rows.append(np.concatenate([pose.ravel(), bounds]))
    path = root / "poses_bounds.npy"
    np.save(path, np.asarray(rows))
    return path


def write_transforms(root: Path, frames: list[dict], **intrinsics) -> Path:
    path = root / "transforms.json"
    path.write_text(json.dumps({**intrinsics, "frames": frames}))
    return path


def opengl_c2w(w2c: np.ndarray) -> list[list[float]]:
    """The transforms.json matrix of an OpenCV world-to-camera."""
    return (np.linalg.inv(w2c) @ np.diag([1.0, -1.0, -1.0, 1.0])).tolist()
