"""Start from an existing 3DGS: `--geometry.from-ply` imports PLYs that other writers made (plyfile in gsplat's
and graphdeco's property orders, SH degree 0 and 3), checks them against the capture and refuses misaligned
or damaged ones in one line, before anything is written."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from plyfile import PlyData, PlyElement

from sadgs.config import DataConfig, GeometryConfig, PipelineConfig, RuntimeConfig
from sadgs.errors import SadgsError
from sadgs.gaussians.model import Gaussians
from sadgs.gaussians.ply import load_ply
from sadgs.geometry.import_ply import Alignment, measure_alignment
from sadgs.geometry.init import gaussians_from_points
from sadgs.geometry.metrics import psnr, ssim
from sadgs.geometry.stage import run_geometry
from sadgs.render import render_gaussians
from sadgs.run_folder import RunFolder
from sadgs.runtime import resolve_runtime
from sadgs.scene import load_image, load_scene

DATA = DataConfig(test_every=5)
CPU_CONFIG = RuntimeConfig(device="cpu", backend="cpu")
CPU = resolve_runtime(CPU_CONFIG)
"""The native CPU rasterizer (the torch reference where it does not build)."""
GEOMETRY = GeometryConfig(iterations=120, sh_degree=3, sh_degree_interval=10, checkpoint_every=0)
"""Enough for the tiny scene's renders to reproduce its photos (about 7 dB better than other views')."""


def _pipeline(from_ply: Path | None = None, data: DataConfig = DATA) -> PipelineConfig:
    return PipelineConfig(runtime=CPU_CONFIG, data=data, geometry=dataclasses.replace(GEOMETRY, from_ply=from_ply))


def write_splat(path: Path, g: Gaussians, order: str) -> Path:
    """`g` as another writer lays it out, via plyfile: `gsplat` (its exporter: x y z f_dc f_rest opacity scale
    rot, no normals) or `graphdeco` (3DGS's save_ply: with nx ny nz); f_rest channel-major in both."""
    n = len(g)
    rest = g.shN.permute(0, 2, 1).reshape(n, -1)
    columns = {k: g.means[:, i] for i, k in enumerate("xyz")}
    if order == "graphdeco":
        columns.update({k: torch.zeros(n) for k in ("nx", "ny", "nz")})
    columns.update({f"f_dc_{i}": g.sh0[:, 0, i] for i in range(3)})
    columns.update({f"f_rest_{i}": rest[:, i] for i in range(rest.shape[1])})
    columns["opacity"] = g.logit_opacities
    columns.update({f"scale_{i}": g.log_scales[:, i] for i in range(3)})
    columns.update({f"rot_{i}": g.quats[:, i] for i in range(4)})
    vertex = np.empty(n, dtype=[(k, "<f4") for k in columns])
    for k, v in columns.items():
        vertex[k] = v.detach().numpy()
    PlyData([PlyElement.describe(vertex, "vertex")], byte_order="<").write(str(path))
    return path


def transformed(g: Gaussians, scale: float = 1.0, rotation: np.ndarray | None = None,
                shift: np.ndarray | None = None) -> Gaussians:
    """`g` moved by x → scale·R·x + shift (the rotation also turns each Gaussian; SH bands kept)."""
    R = torch.eye(3) if rotation is None else torch.tensor(rotation, dtype=torch.float32)
    t = torch.zeros(3) if shift is None else torch.tensor(shift, dtype=torch.float32)
    w = math.sqrt(max(1 + float(R.trace()), 1e-12)) / 2
    q = torch.tensor([w, float(R[2, 1] - R[1, 2]) / (4 * w), float(R[0, 2] - R[2, 0]) / (4 * w), float(R[1, 0] - R[0, 1]) / (4 * w)])
    aw, ax, ay, az = q
    bw, bx, by, bz = g.quats.unbind(-1)
    quats = torch.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                         aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], dim=-1)
    return dataclasses.replace(g, means=g.means @ R.T * scale + t, quats=quats, log_scales=g.log_scales + math.log(scale))


def rotation_x(degrees: float) -> np.ndarray:
    c, s = math.cos(math.radians(degrees)), math.sin(math.radians(degrees))
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def reference_psnr_ssim(g: Gaussians, scene_path: Path, data: DataConfig) -> tuple[float, float]:
    """Test-view PSNR/SSIM of `g`, rendered here directly (not through the import)."""
    scene = load_scene(scene_path, data)
    scores = []
    for cam in scene.test_cameras:
        with torch.no_grad():
            render = render_gaussians(g, [cam], background=0.0, backend=CPU.backend).colors[0].clamp(0, 1)
        truth = torch.from_numpy(np.round(load_image(cam) * 255) / 255).float()
        scores.append((psnr(render, truth), float(ssim(render, truth))))
    return float(np.mean([p for p, _ in scores])), float(np.mean([s for _, s in scores]))


@pytest.fixture(scope="module")
def trained(tiny_scene: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict, Gaussians]:
    """A 120-iteration geometry run of the tiny scene: (run folder, its metrics, its Gaussians)."""
    root = tmp_path_factory.mktemp("trained") / "run"
    metrics = run_geometry(tiny_scene, root, _pipeline(), CPU, progress=False)
    return root, metrics, load_ply(root / "geometry" / "point_cloud.ply")


def test_gsplat_order_sh3_import_gives_the_trained_runs_metrics(trained, tiny_scene, tmp_path):
    trained_root, trained_metrics, g = trained
    source = write_splat(tmp_path / "gsplat.ply", g, "gsplat")
    run = tmp_path / "run"
    metrics = run_geometry(tiny_scene, run, _pipeline(source), CPU, progress=False)

    assert metrics["psnr"] == pytest.approx(trained_metrics["psnr"], abs=1e-4)
    assert metrics["ssim"] == pytest.approx(trained_metrics["ssim"], abs=1e-5)
    assert metrics["sh_degree"] == 3 and metrics["iterations"] == 0 and metrics["n_gaussians"] == len(g)
    assert metrics["n_test_views"] == 2
    identity = metrics["imported_from"]
    assert identity["path"] == str(source.resolve()) and identity["size"] == source.stat().st_size
    assert identity["sha256"] == hashlib.sha256(source.read_bytes()).hexdigest()
    alignment = metrics["alignment"]
    assert alignment["visible"] == 1.0 and alignment["point_distance"] < alignment["thresholds"]["max_point_distance"]
    assert alignment["photo_psnr"] is None  # the sparse points settled it: no renders needed

    stage = run / "geometry"
    assert json.loads((stage / "metrics.json").read_text()) == json.loads(json.dumps(metrics))
    entry = RunFolder(run).manifest()["stages"]["geometry"]
    assert entry["status"] == "complete" and RunFolder(run).is_complete("geometry")
    assert sorted(entry["outputs"]) == ["geometry/metrics.json", "geometry/point_cloud.ply"]
    assert entry["metrics"]["imported_from"] == str(source.resolve()) and entry["metrics"]["sh_degree"] == 3
    assert sorted(p.name for p in (stage / "renders").iterdir()) == ["view_00.png", "view_05.png"]
    assert not (stage / "checkpoint.pt").exists() and not (stage / "training_curve.png").exists()
    imported = load_ply(stage / "point_cloud.ply")
    for name in ("means", "quats", "log_scales", "logit_opacities", "sh0", "shN"):
        torch.testing.assert_close(getattr(imported, name), getattr(g, name), rtol=0, atol=0)
    recorded = RunFolder(run).load_config()
    assert recorded.geometry.from_ply == source.resolve()


def test_graphdeco_order_sh0_import_matches_rendering_the_splat(trained, tiny_scene, tmp_path):
    _, _, g = trained
    dc_only = dataclasses.replace(g, shN=g.shN[:, :0])
    source = write_splat(tmp_path / "point_cloud.ply", dc_only, "graphdeco")
    assert [p.name for p in PlyData.read(str(source))["vertex"].properties][3:6] == ["nx", "ny", "nz"]
    metrics = run_geometry(tiny_scene, tmp_path / "run", _pipeline(source), CPU, progress=False)
    expected_psnr, expected_ssim = reference_psnr_ssim(dc_only, tiny_scene, DATA)
    assert metrics["sh_degree"] == 0
    assert metrics["psnr"] == pytest.approx(expected_psnr, abs=1e-4)
    assert metrics["ssim"] == pytest.approx(expected_ssim, abs=1e-5)


@pytest.mark.parametrize("name, move", [
    ("scaled_x2", dict(scale=2.0)),
    ("translated_by_extent", dict(shift=np.array([1.0, 0.0, 0.0]))),  # × the scene extent below
    ("rotated_90", dict(rotation=rotation_x(90))),
])
def test_misaligned_splat_is_refused_in_one_line_before_anything_is_written(trained, tiny_scene, tmp_path, name, move):
    _, _, g = trained
    if "shift" in move:
        move = dict(shift=move["shift"] * load_scene(tiny_scene, DATA).extent)
    source = write_splat(tmp_path / f"{name}.ply", transformed(g, **move), "gsplat")
    run = tmp_path / "run"
    with pytest.raises(SadgsError) as info:
        run_geometry(tiny_scene, run, _pipeline(source), CPU, progress=False)
    message = str(info.value)
    assert "\n" not in message and message.startswith(f"{source}: this splat is not in the capture's frame: ")
    assert "dataparser_transforms.json" in message and "the same COLMAP model" in message
    assert not run.exists()


def test_damaged_ply_is_one_line_before_anything_is_written(trained, tiny_scene, tmp_path):
    _, _, g = trained
    source = write_splat(tmp_path / "cut.ply", g, "gsplat")
    source.write_bytes(source.read_bytes()[:-100])
    with pytest.raises(SadgsError) as info:
        run_geometry(tiny_scene, tmp_path / "run", _pipeline(source), CPU, progress=False)
    assert str(info.value).startswith(f"{source}: not a readable PLY file (element 'vertex': row ")
    assert "\n" not in str(info.value)
    assert not (tmp_path / "run").exists()


def test_import_replaces_a_finished_training_and_is_never_resumable(trained, tiny_scene, tmp_path):
    from sadgs.pipeline.run import _resumable

    trained_root, _, g = trained
    run = tmp_path / "run"
    shutil.copytree(trained_root, run)
    assert (run / "geometry" / "checkpoint.pt").exists()
    source = write_splat(tmp_path / "splat.ply", g, "gsplat")
    run_geometry(tiny_scene, run, _pipeline(source), CPU, progress=False)
    assert not (run / "geometry" / "checkpoint.pt").exists()
    assert not (run / "geometry" / "training_curve.png").exists()
    assert RunFolder(run).is_complete("geometry") and not _resumable(RunFolder(run), "geometry")
    with pytest.raises(SadgsError, match="--resume continues a geometry training; an imported splat has nothing to resume"):
        run_geometry(tiny_scene, run, _pipeline(source), CPU, resume=True, progress=False)


def test_an_unfinished_training_is_not_replaced_by_an_import(trained, tiny_scene, tmp_path):
    trained_root, _, g = trained
    run = tmp_path / "run"
    shutil.copytree(trained_root, run)
    RunFolder(run).mark("geometry", "interrupted")
    source = write_splat(tmp_path / "splat.ply", g, "gsplat")
    with pytest.raises(SadgsError, match="an unfinished geometry training is here, which --geometry.from-ply would replace"):
        run_geometry(tiny_scene, run, _pipeline(source), CPU, resume=True, progress=False)
    assert (run / "geometry" / "checkpoint.pt").exists()


def test_without_sparse_points_the_photos_decide(trained, tiny_scene, tmp_path):
    """A capture without points3D: an aligned splat renders its photos, a moved one does not."""
    _, _, g = trained
    scene_path = tmp_path / "scene"
    shutil.copytree(tiny_scene, scene_path)
    (scene_path / "sparse" / "0" / "points3D.txt").write_text("")
    scene = load_scene(scene_path, DATA)
    assert scene.points is None or len(scene.points) == 0
    aligned = measure_alignment(scene, g, CPU)
    assert aligned.point_distance is None and aligned.failure() is None
    assert aligned.photo_psnr > aligned.other_view_psnr + 5
    moved = measure_alignment(scene, transformed(g, rotation=rotation_x(90)), CPU)
    assert moved.failure().startswith("its renders of 8 training views score ")


def _point_splat(scene_path: Path, data: DataConfig) -> Gaussians:
    """One opaque Gaussian per sparse point, coloured by it, sized by its 3 nearest neighbours (3DGS's init)."""
    scene = load_scene(scene_path, data)
    colors = np.full_like(scene.points, 0.5) if scene.point_colors is None else np.asarray(scene.point_colors) / 255.0
    return gaussians_from_points(scene.points, colors, 0, 0.9, 3)


@pytest.mark.parametrize("capture, data", [("bird", DataConfig(downscale=8)), ("fern", DataConfig(downscale=4))])
def test_real_capture_point_splat_passes_and_moved_copies_fail(shared_data, tmp_path, capture, data):
    scene_path = shared_data / capture
    g = _point_splat(scene_path, data)
    source = write_splat(tmp_path / "points.ply", g, "gsplat")
    metrics = run_geometry(scene_path, tmp_path / "run", _pipeline(source, data), CPU, progress=False)
    assert metrics["alignment"]["point_distance"] == 0.0 and metrics["alignment"]["visible"] > 0.9
    scene = load_scene(scene_path, data)
    for move in (dict(scale=2.0), dict(shift=np.array([scene.extent, 0, 0])), dict(rotation=rotation_x(90))):
        assert measure_alignment(scene, transformed(g, **move), CPU).failure() is not None, move


def test_either_the_points_or_the_photos_must_agree_and_most_of_the_splat_be_in_view():
    def verdict(visible=1.0, point_distance=None, photo_psnr=20.0, other_view_psnr=18.0):
        return Alignment(visible, point_distance, photo_psnr, other_view_psnr, 8).failure()

    assert verdict(point_distance=0.01) is None  # a point splat: on the points, poor renders
    assert verdict(point_distance=0.3, photo_psnr=25.0) is None  # noisy points, renders match
    assert verdict(photo_psnr=25.0) is None  # no sparse points: the photos decide
    both = verdict(point_distance=0.3)
    assert both == ("its Gaussians lie 0.300 scene sizes from the capture's sparse points (median; aligned: under 0.06); "
                    "its renders of 8 training views score 20.0 dB PSNR against their own photos and 18.0 dB against "
                    "other views' (aligned: 5 dB more on their own)")
    assert verdict(visible=0.2, point_distance=0.0).startswith("only 20% of its opaque Gaussians lie in front of")
    assert verdict(other_view_psnr=None) is None  # one training view and no points: nothing more to judge
    record = Alignment(0.99, 0.01, 25.0, 12.0, 8).to_dict()
    assert record["thresholds"] == {"min_visible": 0.5, "max_point_distance": 0.06, "min_photo_gain_db": 5.0}
