"""The COLMAP text model of a synthetic scene reads back with pycolmap and reprojects its points exactly."""

from __future__ import annotations

import numpy as np
import pycolmap
import pytest
from helpers.synth_fixtures import small_scene

from sadgs.scene.colmap_text import rotation_to_quaternion, write_colmap_text
from sadgs.synthetic.geometry import rotation_xyz
from sadgs.synthetic.views import orbit_cameras
from sadgs.scene.types import Camera


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    return small_scene(tmp_path_factory)


def _quat_to_matrix(q):
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


@pytest.mark.parametrize("angles", [(0, 0, 0), (180, 0, 0), (0, 180, 0), (0, 0, 180), (90, 180, 0), (12, -70, 133), (179.9, 0.1, -90)])
def test_quaternion_round_trip(angles):
    R = rotation_xyz(angles)
    q = rotation_to_quaternion(R)
    assert q[0] >= 0 and np.linalg.norm(q) == pytest.approx(1.0)
    assert np.allclose(_quat_to_matrix(q), R, atol=1e-12)


def test_pycolmap_reads_the_model_and_points_reproject_onto_their_observations(scene):
    spec, out = scene
    rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    cameras = orbit_cameras(spec, out / "images")
    assert len(rec.images) == len(cameras) and len(rec.cameras) == 1
    assert len(rec.points3D) > 100
    cam = rec.cameras[1]
    assert cam.model_name == "PINHOLE" and (cam.width, cam.height) == (spec.image.width, spec.image.height)
    by_name = {im.name: im for im in rec.images.values()}
    for c in cameras:
        pose = by_name[c.name].cam_from_world()
        assert np.allclose(pose.matrix(), c.world_to_camera[:3], atol=1e-9)
    worst = 0.0
    for point in rec.points3D.values():
        assert point.track.length() >= spec.sparse.min_track
        for element in point.track.elements:
            image = rec.images[element.image_id]
            observed = image.points2D[element.point2D_idx].xy
            cam_point = image.cam_from_world() * point.xyz
            projected = rec.cameras[image.camera_id].img_from_cam(cam_point)
            worst = max(worst, float(np.abs(np.asarray(projected) - observed).max()))
    assert worst < 1e-6


def test_sparse_points_take_the_colour_of_the_image_they_were_seen_in(scene):
    spec, out = scene
    rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    from PIL import Image

    images = {im.image_id: np.asarray(Image.open(out / "images" / im.name), dtype=np.float64) for im in rec.images.values()}
    errors = []
    for point in list(rec.points3D.values())[:200]:
        el = point.track.elements[0]
        x, y = rec.images[el.image_id].points2D[el.point2D_idx].xy
        errors.append(np.abs(images[el.image_id][int(y), int(x)] - point.color).max())
    # Colours are Lambert (view-independent); the pixel is a 2×2 average around a nearby point.
    assert np.median(errors) < 25


def test_writer_rejects_mismatched_inputs(tmp_path):
    cam = Camera("a.png", np.array([[50.0, 0, 20], [0, 50.0, 15], [0, 0, 1]]), np.eye(4), 40, 30, tmp_path / "a.png")
    with pytest.raises(ValueError):
        write_colmap_text(tmp_path, [cam], np.zeros((2, 3)), np.zeros((1, 3), np.uint8), [[], []])
    skewed = Camera("b.png", np.array([[50.0, 1.0, 20], [0, 50.0, 15], [0, 0, 1]]), np.eye(4), 40, 30, tmp_path / "b.png")
    with pytest.raises(ValueError):
        write_colmap_text(tmp_path, [skewed], np.zeros((0, 3)), np.zeros((0, 3), np.uint8), [])
