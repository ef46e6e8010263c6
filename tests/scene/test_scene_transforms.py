import json
import math

import numpy as np
import pytest
from helpers.scene_builders import opengl_c2w, ring_poses, write_images, write_transforms

from sadgs.config import DataConfig
from sadgs.errors import SadgsError
from sadgs.scene import load_image, load_scene


def test_fox_has_every_frame_and_cameras_look_at_a_common_centre(shared_data):
    frames = json.loads((shared_data / "fox" / "transforms.json").read_text())["frames"]
    scene = load_scene(shared_data / "fox", DataConfig())
    assert scene.format == "transforms" and len(scene.cameras) == len(frames) == 67
    camera = scene.cameras[0]
    assert camera.name == "0001.jpg" and (camera.width, camera.height) == (1080, 1920)
    np.testing.assert_allclose(camera.K, [[1375.52, 0, 554.558], [0, 1374.49, 965.268], [0, 0, 1]])
    assert camera.distortion is not None and camera.distortion[0] == pytest.approx(0.0578421)
    centres = np.stack([c.center for c in scene.cameras])
    forwards = np.stack([c.world_to_camera[2, :3] for c in scene.cameras])  # optical axes in world
    projectors = np.eye(3)[None] - forwards[:, :, None] * forwards[:, None, :]
    focus = np.linalg.solve(projectors.sum(0), np.einsum("nij,nj->i", projectors, centres))
    to_focus = focus - centres
    cosines = np.sum(to_focus * forwards, 1) / np.linalg.norm(to_focus, axis=1)
    assert np.degrees(np.arccos(cosines)).max() < 25  # the focus is in front of every camera, near its axis


def test_synthetic_transforms_poses_intrinsics_and_extension_less_paths(tmp_path):
    w2cs = ring_poses(3)
    write_images(tmp_path / "train", ["r_0.png", "r_1.png", "r_2.png"], (40, 30))
    frames = [{"file_path": f"./train/r_{i}", "transform_matrix": opengl_c2w(w2c)} for i, w2c in enumerate(w2cs)]
    frames[2]["fl_x"] = 50.0  # per-frame intrinsics override the top level
    write_transforms(tmp_path, frames, camera_angle_x=2 * math.atan(20 / 40))
    scene = load_scene(tmp_path, DataConfig(test_every=0))
    assert [c.name for c in scene.cameras] == ["train/r_0.png", "train/r_1.png", "train/r_2.png"]
    for camera, w2c in zip(scene.cameras, w2cs):
        np.testing.assert_allclose(camera.world_to_camera, w2c, atol=1e-9)
        assert (camera.width, camera.height) == (40, 30) and camera.distortion is None
    np.testing.assert_allclose(scene.cameras[0].K, [[40, 0, 20], [0, 40, 15], [0, 0, 1]])
    assert scene.cameras[2].K[0, 0] == pytest.approx(50.0) and scene.cameras[2].K[1, 1] == pytest.approx(50.0)


def test_transforms_images_n_and_distortion(tmp_path):
    names = ["a.png", "b.png"]
    write_images(tmp_path / "images", names, (40, 20))
    write_images(tmp_path / "images_2", names, (20, 10))
    frames = [{"file_path": f"images/{n}", "transform_matrix": opengl_c2w(w2c)} for n, w2c in zip(names, ring_poses(2))]
    write_transforms(tmp_path, frames, fl_x=30.0, fl_y=31.0, cx=20.0, cy=10.0, w=40.0, h=20.0, k1=0.01, p2=0.001)
    scene = load_scene(tmp_path, DataConfig(downscale=2))
    camera = scene.cameras[0]
    assert camera.image_path.parent.name == "images_2" and camera.name == "a.png"
    np.testing.assert_allclose(camera.K, [[15, 0, 10], [0, 15.5, 5], [0, 0, 1]])
    np.testing.assert_allclose(camera.distortion, [0.01, 0, 0, 0.001, 0])
    assert camera.source_model == "OPENCV"
    assert load_image(camera).shape == (10, 20, 3)


def test_transforms_without_frames_is_error(tmp_path):
    write_transforms(tmp_path, [], fl_x=30.0)
    with pytest.raises(SadgsError, match=r"transforms\.json: has no frames") as info:
        load_scene(tmp_path, DataConfig())
    assert "\n" not in str(info.value)
    (tmp_path / "transforms.json").write_text(json.dumps({"fl_x": 30.0}))
    with pytest.raises(SadgsError, match="has no frames"):
        load_scene(tmp_path, DataConfig())


def test_transforms_missing_frame_is_error_or_skipped(tmp_path):
    write_images(tmp_path / "images", ["a.png"], (8, 8))
    frames = [{"file_path": f"images/{n}", "transform_matrix": opengl_c2w(w2c)} for n, w2c in zip(["a.png", "b.png"], ring_poses(2))]
    write_transforms(tmp_path, frames, fl_x=8.0)
    with pytest.raises(SadgsError, match=r"images/b\.png: image listed by the poses is absent"):
        load_scene(tmp_path, DataConfig())
    assert [c.name for c in load_scene(tmp_path, DataConfig(missing_images="skip")).cameras] == ["a.png"]


def test_transforms_fisheye_is_refused_and_bad_matrix_named(tmp_path):
    write_images(tmp_path / "images", ["a.png"], (8, 8))
    frame = {"file_path": "images/a.png", "transform_matrix": opengl_c2w(ring_poses(1)[0])}
    write_transforms(tmp_path, [frame], fl_x=8.0, camera_model="OPENCV_FISHEYE")
    with pytest.raises(SadgsError, match="camera_model OPENCV_FISHEYE is not supported"):
        load_scene(tmp_path, DataConfig())
    write_transforms(tmp_path, [{**frame, "transform_matrix": [[1, 0], [0, 1]]}], fl_x=8.0)
    with pytest.raises(SadgsError, match=r"frames\[0\]: transform_matrix must be a finite 4x4"):
        load_scene(tmp_path, DataConfig())


def test_nerfstudio_point_cloud_is_read(tmp_path):
    from plyfile import PlyData, PlyElement

    write_images(tmp_path / "images", ["a.png", "b.png"], (8, 8))
    frames = [{"file_path": f"images/{n}", "transform_matrix": opengl_c2w(w2c)} for n, w2c in zip(["a.png", "b.png"], ring_poses(2))]
    vertex = np.array([(0.0, 1.0, 2.0, 10, 20, 30)], dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    PlyData([PlyElement.describe(vertex, "vertex")]).write(str(tmp_path / "sparse_pc.ply"))
    write_transforms(tmp_path, frames, fl_x=8.0, ply_file_path="sparse_pc.ply")
    scene = load_scene(tmp_path, DataConfig())
    np.testing.assert_allclose(scene.points, [[0, 1, 2]])
    np.testing.assert_array_equal(scene.point_colors, [[10, 20, 30]])
