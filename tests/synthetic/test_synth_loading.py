"""The generated scene goes through the same readers as a real capture: load_scene, inspect, the LERF reader."""

from __future__ import annotations

import numpy as np
from scipy import ndimage
from helpers.synth_fixtures import small_scene

from sadgs.config import DataConfig
from sadgs.evaluation.labels import read_lerf_labels
from sadgs.priors.formats import read_track_mask
from sadgs.scene import load_image, load_scene
from sadgs.scene.inspect import describe_scene
from sadgs.synthetic.contours import largest_component, upscale_mask
from sadgs.synthetic.views import orbit_cameras


def test_load_scene_reads_cameras_points_and_split(tmp_path_factory):
    spec, out = small_scene(tmp_path_factory)
    scene = load_scene(out, DataConfig())
    assert scene.format == "colmap"
    expected = orbit_cameras(spec, out / "images")
    assert [c.name for c in scene.cameras] == [c.name for c in expected]
    for got, want in zip(scene.cameras, expected):
        assert np.allclose(got.K, want.K) and np.allclose(got.world_to_camera, want.world_to_camera, atol=1e-9)
        assert (got.width, got.height) == (spec.image.width, spec.image.height)
    assert [c.name for c in scene.test_cameras] == [c.name for i, c in enumerate(expected) if i % 8 == 0]
    assert scene.points is not None and len(scene.points) > 100
    image = load_image(scene.cameras[0])
    assert image.shape == (spec.image.height, spec.image.width, 3) and 0.0 <= image.min() and image.max() <= 1.0


def test_inspect_sees_the_priors(tmp_path_factory):
    _, out = small_scene(tmp_path_factory)
    text = "\n".join(describe_scene(out, DataConfig()))
    assert "format      colmap" in text and "cameras     24" in text
    assert "object_mask present" in text and "descriptions present" in text and "label       present" in text


def test_lerf_reader_gets_back_the_visible_objects(tmp_path_factory):
    spec, out = small_scene(tmp_path_factory)
    frames = read_lerf_labels(out / "label" / spec.scene)
    assert [f.index for f in frames] == list(range(spec.orbit.views))
    queries = [o.query for o in spec.objects]
    for frame in frames[::4]:
        ids = read_track_mask(out / "ground_truth" / "ids" / f"frame_{frame.index + 1:05d}.png")
        for category, label in frame.categories.items():
            visible = ids == queries.index(category) + 1
            upscaled = upscale_mask(visible, spec.labels.scale)
            assert (label.mask == ndimage.binary_fill_holes(largest_component(upscaled))).all()
