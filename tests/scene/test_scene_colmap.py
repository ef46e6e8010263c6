import numpy as np
import pytest
from helpers.scene_builders import pinhole_colmap_scene, ring_poses, write_colmap_text, write_images

from sadgs.config import DataConfig
from sadgs.errors import SadgsError
from sadgs.scene import load_image, load_scene
from sadgs.scene.colmap import intrinsics_from_colmap


def project(camera, points):
    cam = points @ camera.world_to_camera[:3, :3].T + camera.world_to_camera[:3, 3]
    uv = cam[:, :2] / cam[:, 2:3] * np.diag(camera.K)[:2] + camera.K[:2, 2]
    return uv, cam[:, 2]


def test_bird_colmap_has_184_cameras_and_points(shared_data):
    scene = load_scene(shared_data / "bird", DataConfig())
    assert scene.format == "colmap"
    assert len(scene.cameras) == 184
    assert [c.name for c in scene.cameras] == sorted(c.name for c in scene.cameras)
    assert len(scene.test_cameras) == 23 and scene.cameras[0].split == "test" and scene.cameras[1].split == "train"
    assert scene.points.shape == (6271, 3) and scene.point_colors.dtype == np.uint8
    assert (scene.cameras[0].width, scene.cameras[0].height) == (544, 960)


def test_bird_observed_points_reproject_onto_their_keypoints(shared_data):
    """Each image's observed 3D points, projected with our K and world-to-camera, land on COLMAP's keypoints."""
    import pycolmap

    scene = load_scene(shared_data / "bird", DataConfig())
    rec = pycolmap.Reconstruction(str(shared_data / "bird" / "sparse" / "0"))
    by_name = {c.name: c for c in scene.cameras}
    errors, inside = [], []
    for image in list(rec.images.values())[::10]:
        camera = by_name[image.name]
        observed = [p for p in image.points2D if p.has_point3D()]
        xy = np.array([p.xy for p in observed])
        uv, depth = project(camera, np.array([rec.points3D[p.point3D_id].xyz for p in observed]))
        errors.append(np.linalg.norm(uv - xy, axis=1))
        ok = (depth > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < camera.width) & (uv[:, 1] >= 0) & (uv[:, 1] < camera.height)
        inside.append(ok.mean())
        assert np.all(depth[depth > 0] < 20 * scene.extent)
    assert np.median(np.concatenate(errors)) < 2.0
    assert min(inside) > 0.95


def test_bird_downscale_resizes_in_memory_and_scales_k(shared_data):
    full = load_scene(shared_data / "bird", DataConfig())
    half = load_scene(shared_data / "bird", DataConfig(downscale=2))
    camera = half.cameras[5]
    assert (camera.width, camera.height) == (272, 480)
    np.testing.assert_allclose(camera.K[:2], full.cameras[5].K[:2] / 2)
    image = load_image(camera)
    assert image.shape == (480, 272, 3) and image.dtype == np.float32 and 0 <= image.min() and image.max() <= 1


def test_text_model_with_images_n_folder_is_used_for_downscale(tmp_path):
    pinhole_colmap_scene(tmp_path, n=3, size=(40, 20))
    write_images(tmp_path / "images_2", ["000.png", "001.png", "002.png"], (20, 10))
    scene = load_scene(tmp_path, DataConfig(downscale=2, test_every=0))
    assert all(c.image_path.parent.name == "images_2" for c in scene.cameras)
    assert (scene.cameras[0].width, scene.cameras[0].height) == (20, 10)
    np.testing.assert_allclose(scene.cameras[0].K, [[15, 0, 10], [0, 15, 5], [0, 0, 1]])
    assert scene.test_cameras == []
    assert scene.points.shape == (50, 3)


def test_images_n_lacking_the_model_names_falls_back_to_resizing(tmp_path):
    pinhole_colmap_scene(tmp_path, n=2, size=(40, 20))
    write_images(tmp_path / "images_2", ["image000.png", "image001.png"], (20, 10))
    scene = load_scene(tmp_path, DataConfig(downscale=2))
    assert scene.cameras[0].image_path.parent.name == "images"
    assert load_image(scene.cameras[0]).shape == (10, 20, 3)


def test_distortion_models_map_to_opencv_coefficients():
    K, d = intrinsics_from_colmap("SIMPLE_RADIAL", np.array([100, 50, 40, 0.1]), "x", 1)
    np.testing.assert_allclose(K, [[100, 0, 50], [0, 100, 40], [0, 0, 1]])
    np.testing.assert_allclose(d, [0.1, 0, 0, 0, 0])
    _, d = intrinsics_from_colmap("RADIAL", np.array([100, 50, 40, 0.1, -0.02]), "x", 1)
    np.testing.assert_allclose(d, [0.1, -0.02, 0, 0, 0])
    K, d = intrinsics_from_colmap("OPENCV", np.array([100, 90, 50, 40, 0.1, -0.02, 0.001, 0.002]), "x", 1)
    np.testing.assert_allclose(K, [[100, 0, 50], [0, 90, 40], [0, 0, 1]])
    np.testing.assert_allclose(d, [0.1, -0.02, 0.001, 0.002, 0])
    _, d = intrinsics_from_colmap("SIMPLE_PINHOLE", np.array([100, 50, 40]), "x", 1)
    assert d is None


def test_opencv_camera_is_loaded_with_distortion(tmp_path):
    pinhole_colmap_scene(tmp_path, n=2, size=(32, 24), model="OPENCV", params=[30, 30, 16, 12, 0.05, 0.01, 0.001, 0.0])
    scene = load_scene(tmp_path, DataConfig())
    assert scene.cameras[0].source_model == "OPENCV"
    np.testing.assert_allclose(scene.cameras[0].distortion, [0.05, 0.01, 0.001, 0.0, 0.0])
    assert load_image(scene.cameras[0]).shape == (24, 32, 3)


def test_unsupported_camera_model_is_one_line_error(tmp_path):
    pinhole_colmap_scene(tmp_path, n=2, model="OPENCV_FISHEYE", params=[30, 30, 16, 12, 0.1, 0, 0, 0])
    with pytest.raises(SadgsError, match=r"cameras\.txt: camera 1 uses the unsupported model OPENCV_FISHEYE") as info:
        load_scene(tmp_path, DataConfig())
    assert "\n" not in str(info.value)


def test_listed_image_absent_is_error_or_skipped(tmp_path):
    pinhole_colmap_scene(tmp_path, n=3)
    (tmp_path / "images" / "001.png").unlink()
    with pytest.raises(SadgsError, match=r"images/001\.png: image listed by the poses is absent"):
        load_scene(tmp_path, DataConfig())
    scene = load_scene(tmp_path, DataConfig(missing_images="skip"))
    assert [c.name for c in scene.cameras] == ["000.png", "002.png"]


def test_mixed_image_sizes_under_one_camera_is_error(tmp_path):
    pinhole_colmap_scene(tmp_path, n=3, size=(32, 24))
    write_images(tmp_path / "images", ["002.png"], (30, 24))
    with pytest.raises(SadgsError, match=r"002\.png: is 30x24 but 000\.png of the same camera \(COLMAP camera 1\) is 32x24"):
        load_scene(tmp_path, DataConfig())


def test_two_cameras_may_have_two_sizes(tmp_path):
    names = ["a.png", "b.png"]
    write_images(tmp_path / "images", ["a.png"], (32, 24))
    write_images(tmp_path / "images", ["b.png"], (16, 16))
    cams = [(1, "PINHOLE", 32, 24, [30, 30, 16, 12]), (2, "SIMPLE_PINHOLE", 16, 16, [20, 8, 8])]
    write_colmap_text(tmp_path, cams, [(n, i + 1, w2c) for i, (n, w2c) in enumerate(zip(names, ring_poses(2)))])
    scene = load_scene(tmp_path, DataConfig())
    assert [(c.width, c.height) for c in scene.cameras] == [(32, 24), (16, 16)]
    assert scene.points is None


def test_image_size_inconsistent_with_intrinsics_is_error(tmp_path):
    pinhole_colmap_scene(tmp_path, n=2, size=(32, 24))
    write_images(tmp_path / "images", ["000.png", "001.png"], (24, 32))
    with pytest.raises(SadgsError, match=r"000\.png: is 24x32, which does not match the 32x24"):
        load_scene(tmp_path, DataConfig())


def test_unreadable_model_is_one_line_error(tmp_path):
    pinhole_colmap_scene(tmp_path, n=2)
    (tmp_path / "sparse" / "0" / "images.txt").write_text("not a colmap line\n")
    with pytest.raises(SadgsError, match=r"sparse/0: cannot read the COLMAP model") as info:
        load_scene(tmp_path, DataConfig())
    assert "\n" not in str(info.value)


def test_incomplete_model_names_the_missing_file(tmp_path):
    pinhole_colmap_scene(tmp_path, n=2)
    (tmp_path / "sparse" / "0" / "images.txt").unlink()
    with pytest.raises(SadgsError, match=r"incomplete COLMAP model: images\.txt missing"):
        load_scene(tmp_path, DataConfig(format="colmap"))


def test_scene_centre_and_extent_follow_3dgs(tmp_path):
    pinhole_colmap_scene(tmp_path, n=4)
    scene = load_scene(tmp_path, DataConfig(test_every=0))
    np.testing.assert_allclose(scene.center, [0, -1, 0], atol=1e-9)
    assert scene.extent == pytest.approx(4.0 * 1.1)
