"""A tiny run folder with a complete semantic stage whose answers are known, for `sadgs eval` and `sadgs run`.

Scene (transforms.json, 80×60: the LERF-OVS 30×30 box filter needs room): two flat squares of Gaussians in z = 0, object 1 at x ∈ [−1.2, −0.1] and object 2
at x ∈ [0.1, 1.2], y ∈ [−0.8, 0.8], seen by 4 cameras at z = 3 looking down. Object k's Gaussians carry the
one-hot feature e_k and φ maps e_k exactly to the text embedding of its name (W1 = identity on the first 16 hidden
units, W2's column k = the embedding), so "red mug" is relevant on object 1 only and "green plant" on object 2.
LERF-OVS labels (frame_00001..4 = the 4 cameras) hold both squares' polygons and boxes.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from sadgs.config import demo_preset
from sadgs.gaussians.model import Gaussians, rgb_to_sh0
from sadgs.run_folder import RunFolder

W, H, FOCAL, DEPTH = 80, 60, 75.0, 3.0
CAMERA_X = (-0.15, -0.05, 0.05, 0.15)
OBJECTS = {"red mug": (-1.2, -0.1), "green plant": (0.1, 1.2)}
Y_RANGE = (-0.8, 0.8)


def _gaussians() -> Gaussians:
    means, features = [], []
    spacing = 0.1
    for k, (x0, x1) in enumerate(OBJECTS.values()):
        for x in np.arange(x0 + spacing / 2, x1, spacing):
            for y in np.arange(Y_RANGE[0] + spacing / 2, Y_RANGE[1], spacing):
                means.append((x, y, 0.0))
                features.append(np.eye(16)[k])
    n = len(means)
    return Gaussians(
        means=torch.tensor(means, dtype=torch.float32),
        quats=torch.tensor([[1.0, 0.0, 0.0, 0.0]]).repeat(n, 1),
        log_scales=torch.log(torch.tensor([[0.06, 0.06, 0.01]])).repeat(n, 1),
        logit_opacities=torch.full((n,), 4.0),
        sh0=rgb_to_sh0(torch.full((n, 3), 0.5)).unsqueeze(1),
        shN=torch.zeros(n, 0, 3),
        features=torch.tensor(np.array(features), dtype=torch.float32),
    )


def square_polygon(camera_x: float, x0: float, x1: float, scale: float = 1.0) -> list[list[float]]:
    """The square's corners in pixels of the camera at `camera_x` (labels `scale` times the camera size)."""
    def pixel(x: float, y: float) -> list[float]:
        return [((x - camera_x) / DEPTH * FOCAL + W / 2) * scale, (-y / DEPTH * FOCAL + H / 2) * scale]

    return [pixel(x0, Y_RANGE[0]), pixel(x1, Y_RANGE[0]), pixel(x1, Y_RANGE[1]), pixel(x0, Y_RANGE[1])]


def write_labels(folder: Path, scale: float = 1.0) -> Path:
    from sadgs.evaluation.labels import label_object, write_lerf_label

    for i, cx in enumerate(CAMERA_X):
        objects = []
        for name, (x0, x1) in OBJECTS.items():
            polygon = square_polygon(cx, x0, x1, scale)
            xs, ys = [p[0] for p in polygon], [p[1] for p in polygon]
            objects.append(label_object(name, polygon, [min(xs), min(ys), max(xs), max(ys)]))
        name = f"frame_{i + 1:05d}"
        write_lerf_label(folder / f"{name}.json", f"{name}.jpg", round(H * scale), round(W * scale), objects)
    return folder


def write_scene(root: Path) -> Path:
    scene = root / "scene"
    (scene / "images").mkdir(parents=True)
    frames = []
    for i, cx in enumerate(CAMERA_X):
        name = f"frame_{i:02d}.png"
        Image.fromarray(np.full((H, W, 3), 128, np.uint8)).save(scene / "images" / name)
        c2w = np.eye(4)
        c2w[0, 3], c2w[2, 3] = cx, DEPTH
        frames.append({"file_path": f"images/{name}", "transform_matrix": c2w.tolist()})
    (scene / "transforms.json").write_text(
        json.dumps({"fl_x": FOCAL, "fl_y": FOCAL, "cx": W / 2, "cy": H / 2, "w": W, "h": H, "frames": frames}))
    return scene


def make_semantic_run(root: Path, encoder, *, semantic: bool = True) -> Path:
    """Scene + run folder (geometry, priors and — unless `semantic=False` — semantic complete); returns the run."""
    from sadgs.gaussians.ply import save_ply
    from sadgs.semantic.head import ProjectionHead, save_head

    scene = write_scene(root)
    run_dir = root / "run"
    run = RunFolder(run_dir)
    cfg = demo_preset()  # as a real run records them: the priors' specs resolved to paths
    cfg.priors.masks, cfg.priors.describer = f"import-gg:{scene / 'object_mask'}", f"file:{scene / 'descriptions.json'}"
    run.save_config(cfg)
    run.set_data(scene)
    g = _gaussians()
    for stage in ("geometry", "priors"):
        with run.stage(stage) as rec:
            marker = run_dir / stage / "made_by_test.txt"
            marker.parent.mkdir(parents=True, exist_ok=True)
            marker.write_text("written by the test fixture\n")
            rec.output(marker)
    if not semantic:
        return run_dir
    with run.stage("semantic") as rec:
        out = run_dir / "semantic"
        save_ply(out / "point_cloud.ply", g)
        embeddings = encoder.encode(list(OBJECTS))
        head = ProjectionHead(16, 128, embeddings.shape[1])
        with torch.no_grad():
            head.fc1.weight.zero_()
            head.fc1.weight[:16, :16] = torch.eye(16)
            head.fc1.bias.zero_()
            head.fc2.weight.zero_()
            head.fc2.weight[:, : len(OBJECTS)] = torch.from_numpy(embeddings.T.copy())
            head.fc2.bias.zero_()
        save_head(head, out, encoder=encoder.name)
        for name in ("point_cloud.ply", "head.safetensors", "head.json"):
            rec.output(out / name)
    return run_dir
