import numpy as np
import pytest
from helpers.scene_builders import ring_poses, write_images, write_llff

from sadgs.config import DataConfig
from sadgs.errors import SadgsError
from sadgs.scene import load_image, load_scene
from sadgs.scene.llff import llff_to_opencv_c2w


def umeyama(source: np.ndarray, target: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Similarity (s, R, t) minimising |target - (s R source + t)|² (Umeyama 1991)."""
    mu_s, mu_t = source.mean(0), target.mean(0)
    xs, xt = source - mu_s, target - mu_t
    U, D, Vt = np.linalg.svd(xt.T @ xs / len(source))
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1
    R = U @ S @ Vt
    s = np.trace(np.diag(D) @ S) / xs.var(0).sum()
    return s, R, mu_t - s * R @ mu_s


def rotation_angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))


def test_bird_llff_has_184_cameras_and_agrees_with_colmap(shared_data):
    colmap = load_scene(shared_data / "bird", DataConfig())
    llff = load_scene(shared_data / "bird", DataConfig(format="llff"))
    assert llff.format == "llff" and len(llff.cameras) == 184
    assert [c.name for c in llff.cameras] == [c.name for c in colmap.cameras]
    source = np.stack([c.center for c in colmap.cameras])
    target = np.stack([c.center for c in llff.cameras])
    s, R, t = umeyama(source, target)
    residual = np.linalg.norm(target - (s * source @ R.T + t), axis=1)
    assert residual.max() < 1e-3 * llff.extent
    # camera rotations agree once the world is mapped by the same similarity: R_llff = R_colmap · Rᵀ
    angles = [
        rotation_angle_deg(a.world_to_camera[:3, :3] @ R.T @ b.world_to_camera[:3, :3].T)
        for a, b in zip(colmap.cameras, llff.cameras)
    ]
    assert max(angles) < 0.1


def test_fern_llff_20_cameras_points_project_inside_at_bounded_depth(shared_data):
    scene = load_scene(shared_data / "fern", DataConfig())
    assert scene.format == "llff" and len(scene.cameras) == 20
    camera = scene.cameras[0]
    assert camera.image_path.parent.name == "images_8" and (camera.width, camera.height) == (504, 378)
    np.testing.assert_allclose(camera.K[0, 0], 3260.526 / 8, rtol=1e-4)
    assert scene.points.shape == (10091, 3)
    for camera in scene.cameras:
        cam = scene.points.astype(np.float64) @ camera.world_to_camera[:3, :3].T + camera.world_to_camera[:3, 3]
        uv = cam[:, :2] / cam[:, 2:3] * np.diag(camera.K)[:2] + camera.K[:2, 2]
        inside = (cam[:, 2] > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < camera.width) & (uv[:, 1] >= 0) & (uv[:, 1] < camera.height)
        assert inside.mean() > 0.95
        near, far = camera.depth_range
        assert np.mean((cam[:, 2] > 0.9 * near) & (cam[:, 2] < 1.1 * far)) > 0.99


def test_fern_downscale_below_the_only_folder_resizes_it(shared_data):
    scene = load_scene(shared_data / "fern", DataConfig(downscale=16))
    assert (scene.cameras[0].width, scene.cameras[0].height) == (252, 189)
    assert load_image(scene.cameras[0]).shape == (189, 252, 3)


def test_llff_axis_order_converts_to_opencv():
    # LLFF columns: down, right, back. A camera whose down is world +y, right world +x, back world −z
    # looks along world +z: the OpenCV identity rotation.
    pose = np.array([[0.0, 1, 0, 1], [1, 0, 0, 2], [0, 0, -1, 3]])
    np.testing.assert_allclose(llff_to_opencv_c2w(pose), [[1, 0, 0, 1], [0, 1, 0, 2], [0, 0, 1, 3], [0, 0, 0, 1]])


def test_synthetic_llff_round_trips_poses_and_scales_hwf(tmp_path):
    w2cs = ring_poses(5)
    write_llff(tmp_path, w2cs, hwf=(48, 64, 50.0), bounds=(1.0, 9.0))
    write_images(tmp_path / "images_2", [f"img{i}.png" for i in range(5)], (32, 24))
    scene = load_scene(tmp_path, DataConfig(downscale=2))
    for camera, w2c in zip(scene.cameras, w2cs):
        np.testing.assert_allclose(camera.world_to_camera, w2c, atol=1e-9)
        np.testing.assert_allclose(camera.K, [[25, 0, 16], [0, 25, 12], [0, 0, 1]])
        assert camera.depth_range == (1.0, 9.0)
    assert scene.points is None


def test_poses_bounds_row_count_mismatch_is_error(tmp_path):
    write_llff(tmp_path, ring_poses(4), hwf=(24, 32, 30.0))
    write_images(tmp_path / "images", [f"{i}.png" for i in range(5)], (32, 24))
    with pytest.raises(SadgsError, match=r"poses_bounds\.npy: has 4 rows but images/ holds 5 images") as info:
        load_scene(tmp_path, DataConfig())
    assert "\n" not in str(info.value)


def test_poses_bounds_wrong_shape_is_error(tmp_path):
    np.save(tmp_path / "poses_bounds.npy", np.zeros((3, 15)))
    write_images(tmp_path / "images", ["a.png"], (8, 8))
    with pytest.raises(SadgsError, match=r"poses_bounds\.npy: has shape \(3, 15\), expected \(N, 17\)"):
        load_scene(tmp_path, DataConfig())
