"""A tiny posed scene for the geometry tests: coloured Gaussians rendered by the reference rasterizer from
cameras on a ring, written as a COLMAP text model with noisy sparse points."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from sadgs.synthetic.views import look_at

WIDTH, HEIGHT = 32, 24
N_CAMERAS = 10


def _quat_wxyz(R: np.ndarray) -> np.ndarray:
    w = math.sqrt(max(1.0 + R[0, 0] + R[1, 1] + R[2, 2], 1e-12)) / 2
    return np.array([w, (R[2, 1] - R[1, 2]) / (4 * w), (R[0, 2] - R[2, 0]) / (4 * w), (R[1, 0] - R[0, 1]) / (4 * w)])


def write_tiny_scene(root: Path, seed: int = 0) -> Path:
    from PIL import Image

    from sadgs.render import rasterize

    rng = np.random.default_rng(seed)
    n = 40
    means = rng.uniform(-0.8, 0.8, size=(n, 3))
    colors = rng.uniform(0.1, 0.9, size=(n, 3))
    K = np.array([[28.0, 0, WIDTH / 2], [0, 28.0, HEIGHT / 2], [0, 0, 1]])
    w2cs = [look_at(np.array([3.5 * math.cos(a), 3.5 * math.sin(a), 0.8 + 0.3 * math.sin(3 * a)]), np.zeros(3))
            for a in np.linspace(0, 2 * math.pi, N_CAMERAS, endpoint=False)]
    out = rasterize(
        torch.tensor(means, dtype=torch.float32),
        torch.tensor([[1.0, 0, 0, 0]]).repeat(n, 1),
        torch.full((n, 3), 0.18),
        torch.full((n,), 0.9),
        torch.tensor(colors, dtype=torch.float32),
        torch.tensor(np.stack(w2cs), dtype=torch.float32),
        torch.tensor(K, dtype=torch.float32)[None].repeat(N_CAMERAS, 1, 1),
        WIDTH, HEIGHT, backgrounds=torch.zeros(N_CAMERAS, 3), backend="torch",
    )
    (root / "images").mkdir(parents=True)
    sparse = root / "sparse" / "0"
    sparse.mkdir(parents=True)
    image_lines = []
    for i, (w2c, image) in enumerate(zip(w2cs, out.colors)):
        name = f"view_{i:02d}.png"
        Image.fromarray((image.clamp(0, 1).numpy() * 255 + 0.5).astype(np.uint8)).save(root / "images" / name)
        q, t = _quat_wxyz(w2c[:3, :3]), w2c[:3, 3]
        image_lines.append(f"{i + 1} {' '.join(f'{x:.10f}' for x in (*q, *t))} 1 {name}\n\n")
    (sparse / "cameras.txt").write_text(f"1 PINHOLE {WIDTH} {HEIGHT} {K[0, 0]} {K[1, 1]} {K[0, 2]} {K[1, 2]}\n")
    (sparse / "images.txt").write_text("".join(image_lines))
    points = np.concatenate([means + rng.normal(scale=0.05, size=means.shape), rng.uniform(-0.8, 0.8, (20, 3))])
    point_colors = np.concatenate([colors, rng.uniform(0, 1, (20, 3))])
    (sparse / "points3D.txt").write_text("".join(
        f"{j + 1} {p[0]:.6f} {p[1]:.6f} {p[2]:.6f} {int(c[0] * 255)} {int(c[1] * 255)} {int(c[2] * 255)} 0.5\n"
        for j, (p, c) in enumerate(zip(points, point_colors))
    ))
    return root


@pytest.fixture(scope="session")
def tiny_scene(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_tiny_scene(tmp_path_factory.mktemp("tiny_scene") / "scene")
