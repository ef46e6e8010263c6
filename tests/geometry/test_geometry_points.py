"""Initialisation of captures without sparse points: triangulation from the known poses (pycolmap), frustum
samples, the pairs chosen for a capture, the Gaussian budget, bad image order, fern against its own model."""

from __future__ import annotations

import dataclasses
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from sadgs.config import DataConfig, DensifyConfig, GeometryConfig, TriangulationConfig, preset
from sadgs.errors import SadgsError
from sadgs.geometry.init import check_init, initial_budget, seed_points
from sadgs.geometry.frustum import choose_pairs, depth_bounds, estimate_depth_bounds, frustum_overlap, frustum_points
from sadgs.geometry.triangulate import _fundamental, epipolar_errors
from sadgs.scene.types import Camera, Scene
from sadgs.synthetic.views import look_at


def _ring(n: int, radius: float = 4.0, size: tuple[int, int] = (64, 48)) -> list[Camera]:
    """Cameras on a ring around the origin, looking at it, named in ring order."""
    f = 0.78 * size[0]  # a 65° horizontal field of view
    K = np.array([[f, 0, size[0] / 2], [0, f, size[1] / 2], [0, 0, 1]])
    return [Camera(name=f"{i:03d}.png", K=K, world_to_camera=look_at(np.array([radius * math.cos(a), radius * math.sin(a), 0.5]), np.zeros(3)),
                   width=size[0], height=size[1], image_path=Path(f"{i:03d}.png"))
            for i, a in enumerate(np.linspace(0, 2 * math.pi, n, endpoint=False))]


def _gradient_image(cam: Camera) -> np.ndarray:
    """An image whose pixel (x, y) has colour (x, y, 7) (mod 256), so a colour names its pixel."""
    y, x = np.mgrid[0 : cam.height, 0 : cam.width]
    return np.stack([x % 256, y % 256, np.full_like(x, 7)], axis=-1).astype(np.uint8)


def test_estimated_bounds_hold_the_point_the_cameras_look_at():
    cams = _ring(12)
    bounds = estimate_depth_bounds(cams, extent=4.4)
    for cam, (near, far) in zip(cams, bounds):
        depth_of_centre = (cam.world_to_camera[:3, :3] @ np.zeros(3) + cam.world_to_camera[:3, 3])[2]
        assert near < depth_of_centre < far
        assert near > 0.01 * 4.4  # it starts where other cameras begin to see the view
    assert depth_bounds(cams, 4.4)[1] == "estimated from the views' overlap"
    llff = [dataclasses.replace(c, depth_range=(1.0, 9.0)) for c in cams]
    assert np.array_equal(depth_bounds(llff, 4.4)[0], np.tile([1.0, 9.0], (12, 1)))


def test_pairs_chosen_for_the_capture():
    cams = _ring(30)
    bounds = estimate_depth_bounds(cams, 4.4)
    overlap = frustum_overlap(cams, bounds)
    assert np.allclose(overlap, overlap.T) and np.all(np.diag(overlap) == 0)
    assert overlap[0, 1] > overlap[0, 15]  # the neighbour shares more of the view than the opposite camera

    mode, pairs = choose_pairs(cams, bounds, TriangulationConfig())
    assert mode == "sequential"  # named along the path: each image's successor overlaps it most
    assert (0, 1) in pairs and (0, 10) in pairs and (0, 11) not in pairs

    shuffled = [cams[i] for i in np.random.default_rng(0).permutation(30)]
    mode, pairs = choose_pairs(shuffled, estimate_depth_bounds(shuffled, 4.4), TriangulationConfig())
    assert mode == "frustum"
    ring_steps = [min(abs(int(shuffled[a].name[:3]) - int(shuffled[b].name[:3])), 30 - abs(int(shuffled[a].name[:3]) - int(shuffled[b].name[:3])))
                  for a, b in pairs]
    assert max(ring_steps) <= 10 and len(pairs) <= 30 * 10  # pairs of cameras that face the same part of the ring

    few = _ring(8)
    mode, pairs = choose_pairs(few, estimate_depth_bounds(few, 4.4), TriangulationConfig())
    assert mode == "exhaustive" and len(pairs) == 28
    mode, _ = choose_pairs(cams, bounds, TriangulationConfig(matching="frustum"))
    assert mode == "frustum"


def test_frustum_points_lie_on_their_camera_ray_between_the_bounds_in_the_pixel_colour():
    cams = _ring(6)
    bounds = np.tile([2.0, 6.0], (6, 1))
    found = frustum_points(cams, lambda i: _gradient_image(cams[i]), bounds, 601, np.random.default_rng(0))
    assert found.points.shape == (601, 3) and found.colors.shape == (601, 3)
    per_camera = [101, 100, 100, 100, 100, 100]
    start = 0
    for cam, m in zip(cams, per_camera):
        p = found.points[start : start + m].astype(np.float64)
        c = found.colors[start : start + m]
        start += m
        p_cam = p @ cam.world_to_camera[:3, :3].T + cam.world_to_camera[:3, 3]
        assert np.all((p_cam[:, 2] >= 2.0 - 1e-4) & (p_cam[:, 2] <= 6.0 + 1e-4))
        uv = (p_cam @ cam.K.T)[:, :2] / p_cam[:, 2:]
        assert np.array_equal(c[:, 0], np.floor(uv[:, 0] + 1e-4).astype(int) % 256)
        assert np.array_equal(c[:, 1], np.floor(uv[:, 1] + 1e-4).astype(int) % 256)


def test_epipolar_error_is_zero_for_the_true_poses_and_large_for_swapped_ones():
    cams = _ring(12, size=(640, 480))
    rng = np.random.default_rng(0)
    world = rng.uniform(-1.0, 1.0, (200, 3))

    def pixels(cam: Camera) -> np.ndarray:
        p = world @ cam.world_to_camera[:3, :3].T + cam.world_to_camera[:3, 3]
        return (p @ cam.K.T)[:, :2] / p[:, 2:]

    a, b, c = cams[0], cams[1], cams[5]
    F = _fundamental(a, b, a.K, b.K)
    assert np.median(epipolar_errors(pixels(a), pixels(b), F)) < 1e-6
    # The images of a and c under the poses of a and b: what a wrong order gives.
    assert np.median(epipolar_errors(pixels(a), pixels(c), F)) > 4.0
    assert _fundamental(a, a, a.K, a.K) is None  # no baseline, no epipolar geometry


def _scene(points: np.ndarray | None) -> Scene:
    cams = _ring(6)
    return Scene(root=Path("scene"), format="colmap", cameras=cams, points=points,
                 point_colors=None if points is None else np.full((len(points), 3), 200, np.uint8),
                 center=np.zeros(3), extent=4.4)


def test_every_initialisation_stays_within_the_share_of_the_cap():
    cfg = GeometryConfig(densify=DensifyConfig(max_gaussians=100), init_random_points=1000)
    assert initial_budget(cfg) == 50
    scene = _scene(np.random.default_rng(0).normal(size=(300, 3)).astype(np.float32))
    images = lambda i: _gradient_image(scene.cameras[i])  # noqa: E731
    sparse = seed_points(scene, cfg, DataConfig(), images)
    assert len(sparse.points) == 50 and sparse.report == {"method": "sparse", "subsampled_from": 300, "points": 50}
    assert all(any(np.array_equal(p, q) for q in scene.points) for p in sparse.points[:5])  # a subset, not new points
    for init in ("random", "frustum"):
        drawn = seed_points(_scene(None), dataclasses.replace(cfg, init=init), DataConfig(), images)
        assert len(drawn.points) == 50 and drawn.report["method"] == init
    with pytest.raises(SadgsError, match="no sparse points"):
        seed_points(_scene(None), dataclasses.replace(cfg, init="sparse"), DataConfig(), images)
    with pytest.raises(SadgsError, match="init-random-points"):
        seed_points(_scene(None), dataclasses.replace(cfg, init="frustum", init_random_points=0), DataConfig(), images)


def test_check_init_resolves_auto_and_refuses_what_cannot_start():
    assert check_init(_scene(np.zeros((3, 3), np.float32)), GeometryConfig()) == "sparse"
    assert check_init(_scene(None), GeometryConfig()) == "triangulate"
    one_view = Scene(root=Path("scene"), format="colmap", cameras=_ring(1), center=np.zeros(3), extent=1.0)
    with pytest.raises(SadgsError, match="at least 2 training views"):
        check_init(one_view, GeometryConfig())
    assert check_init(one_view, GeometryConfig(init="frustum")) == "frustum"


def test_without_pycolmaps_triangulation_the_frustum_samples_start_with_a_warning(monkeypatch):
    import pycolmap

    monkeypatch.delattr(pycolmap, "triangulate_points")
    scene = _scene(None)
    cfg = GeometryConfig(init="triangulate", densify=DensifyConfig(max_gaussians=100), init_random_points=1000)
    with pytest.warns(UserWarning, match="has no triangulate_points .*: the geometry starts from 50 frustum samples"):
        found = seed_points(scene, cfg, DataConfig(), lambda i: _gradient_image(scene.cameras[i]))
    assert found.report["method"] == "frustum" and len(found.points) == 50


def test_a_capture_without_points_falls_back_to_frustum_samples_and_densifies_under_demo(tiny_scene, tmp_path):
    """The tiny 32×24 scene has too little texture for SIFT: triangulation finds too few points, frustum
    samples fill in with a warning, half of demo's 10k cap, and demo's first refinement (iteration 200) grows
    them. To stay short the trainer jumps to iteration 190 (a full run grew 5000 → 5370 there, see the
    commit); the refinement averages the gradients it has seen since the start."""
    from sadgs.geometry.trainer import GeometryTrainer
    from sadgs.run_folder import RunFolder
    from sadgs.runtime import resolve_runtime
    from sadgs.scene import load_scene

    scene_dir = tmp_path / "scene"
    shutil.copytree(tiny_scene, scene_dir)
    (scene_dir / "sparse" / "0" / "points3D.txt").write_text("")
    data = DataConfig(test_every=5)
    scene = load_scene(scene_dir, data)
    assert scene.points is None or len(scene.points) == 0
    demo = preset("demo")
    cfg = demo.geometry
    runtime = resolve_runtime(dataclasses.replace(demo.runtime, device="cpu", backend="cpu"))
    with pytest.warns(UserWarning, match=r"triangulation found \d+ points \(fewer than --geometry.triangulation.min-points 100\)"):
        trainer = GeometryTrainer(scene, cfg, data, runtime, points_run=RunFolder(tmp_path / "run"), progress=False)
    report = trainer.init_report
    assert report["method"] == "triangulate" and report["triangulated"] < 100 and report["frustum_samples"] > 0
    assert len(trainer) == report["points"] == initial_budget(cfg) == cfg.densify.max_gaussians // 2
    assert (tmp_path / "run" / "points" / "report.json").is_file()
    start = len(trainer)
    first_refinement = cfg.densify.refine_start_iter + cfg.densify.refine_every
    trainer.step = first_refinement - 10
    while trainer.step <= first_refinement:
        trainer.train_step()
    assert start < len(trainer) <= cfg.densify.max_gaussians


# ---- real captures ---------------------------------------------------------------------------------------
def _listing(folder: Path) -> dict[str, int]:
    return {str(p.relative_to(folder)): p.stat().st_mtime_ns for p in sorted(folder.rglob("*"))}


def test_fern_points_agree_with_its_own_colmap_model_and_geometry_reuses_them(shared_data, tmp_path, capsys):
    """`sadgs points` on fern (LLFF, 17 training views at 504×378) against the points3D.bin it ships (COLMAP
    at 4032×3024): ours reproject within 1.5 px and most lie near one of theirs. The geometry stage of the
    same run starts from them without triangulating again; the capture folder is not written."""
    from scipy.spatial import cKDTree

    from sadgs.cli import main
    from sadgs.geometry.triangulate import read_points
    from sadgs.io import read_json
    from sadgs.scene import load_scene

    fern = shared_data / "fern"
    before = _listing(fern)
    run = tmp_path / "run"
    with pytest.raises(SystemExit) as exit_info:
        main(["points", str(fern), "--out", str(run)])
    assert exit_info.value.code == 0
    assert "points: " in capsys.readouterr().out
    report = read_json(run / "points" / "report.json")
    assert report["matching"] == "exhaustive" and report["images"] == 17
    assert report["points"] >= 500 and report["mean_reprojection_error_px"] < 1.5
    assert report["median_epipolar_error_px"] < 1.0  # the poses fit the matches
    assert (run / "points" / "database.db").is_file() and (run / "points" / "sparse" / "0" / "points3D.bin").is_file()

    scene = load_scene(fern, DataConfig())
    ours = read_points(run / "points").points.astype(np.float64)
    theirs = scene.points.astype(np.float64)
    depths = np.concatenate([(theirs @ c.world_to_camera[:3, :3].T + c.world_to_camera[:3, 3])[:, 2] for c in scene.train_cameras])
    distance, _ = cKDTree(theirs).query(ours)
    # A depth error of z·σ/(f·b) ≈ 29 · 0.5 px / (408 px · ~3.5) ≈ 1% for fern's baselines: at most 2% for most.
    assert np.mean(distance <= 0.02 * np.median(depths)) > 0.5

    finished = read_json(run / "manifest.json")["stages"]["points"]["finished"]
    from sadgs.geometry.stage import run_geometry
    from sadgs.runtime import resolve_runtime

    pipeline = preset("paper")
    pipeline = dataclasses.replace(pipeline, geometry=dataclasses.replace(pipeline.geometry, init="triangulate", iterations=1,
                                                                          checkpoint_every=0))
    metrics = run_geometry(fern, run, pipeline, resolve_runtime(dataclasses.replace(pipeline.runtime, device="cpu")), progress=False)
    assert metrics["init"]["method"] == "triangulate" and metrics["init"]["points"] == report["points"]
    assert read_json(run / "manifest.json")["stages"]["points"]["finished"] == finished  # reused, not redone
    assert _listing(fern) == before


def test_images_in_the_wrong_order_are_a_one_line_error(shared_data, tmp_path, capsys):
    """fern with its photos renamed in a shuffled order: the poses no longer belong to their images."""
    from sadgs.cli import main

    fern = shared_data / "fern"
    shuffled = tmp_path / "fern_shuffled"
    (shuffled / "images_8").mkdir(parents=True)
    shutil.copy(fern / "poses_bounds.npy", shuffled / "poses_bounds.npy")
    names = sorted(p.name for p in (fern / "images_8").iterdir())
    order = np.random.default_rng(0).permutation(len(names))
    for name, source in zip(names, (names[i] for i in order)):
        (shuffled / "images_8" / name).symlink_to(fern / "images_8" / source)
    with pytest.raises(SystemExit) as exit_info:
        main(["points", str(shuffled), "--out", str(tmp_path / "run")])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]  # after the progress bars
    assert err.startswith("sadgs: error: ") and "poses and images disagree" in err and "px from the epipolar lines" in err
    print(err)
