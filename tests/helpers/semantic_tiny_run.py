"""A tiny run folder for the semantic stage: 4 cameras looking at two flat objects, geometry and priors
complete, tracker masks with a known error strip and exact ground truth.

Scene: two squares of Gaussians in the plane z = 0, track 1 at x ∈ [−1.2, −0.1], track 2 at
x ∈ [0.1, 1.2], y ∈ [−0.8, 0.8]; cameras at z = 3 looking down −z (OpenGL), slightly shifted in x.
The tracker gives the inner third of object 2 (x ∈ [0.1, 0.45]) to track 1 (GT says 2) in every view, or
only in the views listed in `wrong_views` (an identity error that the other views contradict).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from sadgs.config import AnchorConfig, demo_preset
from sadgs.gaussians.model import Gaussians, rgb_to_sh0
from sadgs.priors.formats import write_descriptions, write_track_mask
from sadgs.run_folder import RunFolder

W, H, FOCAL = 32, 24, 30.0
CAMERA_X = (-0.15, -0.05, 0.05, 0.15)
DEPTH = 3.0
OBJECTS = {1: (-1.2, -0.1), 2: (0.1, 1.2)}
Y_RANGE = (-0.8, 0.8)
WRONG_STRIP = (0.1, 0.45)
DESCRIPTIONS = {
    1: ["red mug", "a red mug", "red coffee mug", "red cup"],
    2: ["green plant", "potted plant", "green potted plant", "plant"],
}


def _gaussians() -> Gaussians:
    xs, ys, colors = [], [], []
    spacing = 0.1
    for track, (x0, x1) in OBJECTS.items():
        for x in np.arange(x0 + spacing / 2, x1, spacing):
            for y in np.arange(Y_RANGE[0] + spacing / 2, Y_RANGE[1], spacing):
                xs.append(x)
                ys.append(y)
                colors.append((0.8, 0.2, 0.2) if track == 1 else (0.2, 0.7, 0.2))
    n = len(xs)
    means = torch.tensor(np.stack([xs, ys, np.zeros(n)], 1), dtype=torch.float32)
    return Gaussians(
        means=means,
        quats=torch.tensor([[1.0, 0.0, 0.0, 0.0]]).repeat(n, 1),
        log_scales=torch.log(torch.tensor([[0.06, 0.06, 0.01]])).repeat(n, 1),
        logit_opacities=torch.full((n,), 4.0),
        sh0=rgb_to_sh0(torch.tensor(colors, dtype=torch.float32)).unsqueeze(1),
        shN=torch.zeros(n, 0, 3),
    )


def _plane_ids(camera_x: float, strip_to: int | None) -> np.ndarray:
    """Which object the ray of each pixel centre hits on z = 0 (0 = nothing)."""
    u = (np.arange(W) + 0.5 - W / 2) / FOCAL * DEPTH + camera_x
    v = -((np.arange(H) + 0.5 - H / 2) / FOCAL * DEPTH)  # OpenCV y down → world y up
    x, y = np.meshgrid(u, v)
    ids = np.zeros((H, W), np.int64)
    inside_y = (y > Y_RANGE[0]) & (y < Y_RANGE[1])
    for track, (x0, x1) in OBJECTS.items():
        ids[inside_y & (x > x0) & (x < x1)] = track
    if strip_to is not None:
        ids[inside_y & (x > WRONG_STRIP[0]) & (x < WRONG_STRIP[1])] = strip_to
    return ids


def make_tiny_run(
    root: Path,
    encoder,
    *,
    extra_mask_id: int | None = None,
    extra_anchor: bool = False,
    camera_x: tuple[float, ...] = CAMERA_X,
    wrong_views: set[int] | None = None,
) -> Path:
    """Write scene + run folder under `root`; return the run folder. View 0 is the test view (test_every 8)."""
    from sadgs.gaussians.ply import save_ply
    from sadgs.priors.anchors import build_anchors, save_anchors

    scene = root / "scene"
    (scene / "images").mkdir(parents=True)
    (scene / "ground_truth" / "ids").mkdir(parents=True)
    frames = []
    for i, cx in enumerate(camera_x):
        name = f"frame_{i:02d}.png"
        Image.fromarray(np.full((H, W, 3), 128, np.uint8)).save(scene / "images" / name)
        c2w = np.eye(4)
        c2w[0, 3], c2w[2, 3] = cx, DEPTH
        frames.append({"file_path": f"images/{name}", "transform_matrix": c2w.tolist()})
        write_track_mask(scene / "ground_truth" / "ids" / f"frame_{i:02d}.png", _plane_ids(cx, None))
    (scene / "transforms.json").write_text(
        json.dumps({"fl_x": FOCAL, "fl_y": FOCAL, "cx": W / 2, "cy": H / 2, "w": W, "h": H, "frames": frames})
    )
    (scene / "ground_truth" / "tracks.json").write_text(json.dumps({"tracks": {"1": {"object_id": 1}, "2": {"object_id": 2}}}))

    run_dir = root / "run"
    run = RunFolder(run_dir)
    cfg = demo_preset()
    run.save_config(cfg)
    run.set_data(scene)
    with run.stage("geometry") as rec:
        save_ply(run_dir / "geometry" / "point_cloud.ply", _gaussians())
        rec.output(run_dir / "geometry" / "point_cloud.ply")
    with run.stage("priors") as rec:
        priors = run_dir / "priors"
        for i, cx in enumerate(camera_x):
            ids = _plane_ids(cx, strip_to=1 if wrong_views is None or i in wrong_views else None)
            if extra_mask_id is not None:
                ids[0, 0] = extra_mask_id
            write_track_mask(priors / "masks" / f"frame_{i:02d}.png", ids)
            rec.output(priors / "masks" / f"frame_{i:02d}.png")
        descriptions = {
            track: [{"view": f"frame_{j % len(camera_x):02d}.png", "text": t} for j, t in enumerate(texts)]
            for track, texts in DESCRIPTIONS.items()
        }
        if extra_anchor:
            descriptions[9] = [{"view": "frame_00.png", "text": "blue vase"}]
        write_descriptions(priors / "descriptions.json", descriptions)
        save_anchors(build_anchors(descriptions, encoder, AnchorConfig()), priors)
        for name in ("descriptions.json", "anchors.json", "anchors.safetensors"):
            rec.output(priors / name)
    return run_dir
