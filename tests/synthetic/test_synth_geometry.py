"""Ray-cast ids and depth agree with the primitives' analytic geometry."""

from __future__ import annotations

import numpy as np
import pytest
from helpers.synth_fixtures import small_scene

from sadgs.priors.formats import read_track_mask
from sadgs.synthetic.geometry import Primitive, bound_radius_of, build_primitives, cast_rays, rotation_xyz
from sadgs.synthetic.spec import PartSpec
from sadgs.synthetic.views import orbit_cameras


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    return small_scene(tmp_path_factory)


SHAPES = [
    PartSpec(shape="sphere", radius=0.3),
    PartSpec(shape="ellipsoid", radii=(0.3, 0.2, 0.4)),
    PartSpec(shape="box", size=(0.5, 0.3, 0.2)),
    PartSpec(shape="cylinder", radius=0.2, height=0.4),
    PartSpec(shape="cone", r_bottom=0.3, r_top=0.05, height=0.4),
    PartSpec(shape="cone", r_bottom=0.25, r_top=0.0, height=0.3),
    PartSpec(shape="torus", major=0.3, minor=0.08),
    PartSpec(shape="bowl", radius=0.3, thickness=0.04),
]


@pytest.mark.parametrize("part", SHAPES, ids=[f"{p.shape}{i}" for i, p in enumerate(SHAPES)])
def test_first_hit_lies_on_the_surface_and_nothing_is_crossed_before(part):
    rng = np.random.default_rng(0)
    prim = Primitive(part.shape, 1, np.array([0.1, -0.2, 0.3]), rotation_xyz((20.0, -35.0, 50.0)), part, bound_radius_of(part))
    origins = rng.normal(size=(4000, 3))
    origins = prim.center + 2.0 * origins / np.linalg.norm(origins, axis=1, keepdims=True)
    targets = prim.center + rng.uniform(-0.35, 0.35, size=(4000, 3))
    dirs = targets - origins
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    hits = cast_rays([prim], origins, dirs)
    hit = np.isfinite(hits.t)
    assert 0.2 < hit.mean() < 1.0
    points = origins[hit] + hits.t[hit, None] * dirs[hit]
    assert np.abs(prim.implicit(prim.to_local(points))).max() < 1e-6
    # Every sample strictly before the hit (and along a missing ray) is outside the solid.
    for frac in np.linspace(0.0, 0.999, 40):
        t = np.where(hit, np.where(hit, hits.t, 0.0) * frac, 4.0 * frac)
        assert (prim.implicit(prim.to_local(origins + t[:, None] * dirs)) > -1e-9).all()


def test_sphere_hit_matches_closed_form():
    part = PartSpec(shape="sphere", radius=0.5)
    prim = Primitive("sphere", 1, np.zeros(3), np.eye(3), part, 0.5)
    origin = np.array([0.0, 0.0, -2.0])
    hits = cast_rays([prim], origin, np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0]]))
    assert hits.t[0] == pytest.approx(1.5, abs=1e-12)
    assert np.isinf(hits.t[1]) and hits.primitive[1] == -1


def test_pixels_unproject_onto_the_object_whose_id_they_carry(scene):
    spec, out = scene
    primitives = build_primitives(spec)
    cameras = orbit_cameras(spec, out / "images")
    checked = 0
    for cam in cameras[::3]:
        stem = cam.name[:-4]
        ids = read_track_mask(out / "ground_truth" / "ids" / f"{stem}.png")
        depth = np.load(out / "ground_truth" / "depth" / f"{stem}.npy")
        assert depth.dtype == np.float32 and ids.shape == depth.shape == (cam.height, cam.width)
        v, u = np.mgrid[: cam.height, : cam.width]
        finite = np.isfinite(depth)
        assert (ids[~finite] == 0).all()  # sky is background
        rays = np.stack([(u + 0.5 - cam.K[0, 2]) / cam.K[0, 0], (v + 0.5 - cam.K[1, 2]) / cam.K[1, 1], np.ones_like(u, float)], -1)
        cam_pts = rays[finite] * depth[finite, None].astype(np.float64)
        R, t = cam.world_to_camera[:3, :3], cam.world_to_camera[:3, 3]
        world = (cam_pts - t) @ R
        pix_ids = ids[finite]
        on_surface = np.full(len(world), np.inf)
        for prim in primitives:
            value = prim.implicit(prim.to_local(world))
            # float32 depth: a point is ~1e-7 relative off the surface; no point is deep inside any solid
            assert (value > -1e-5).all()
            mine = pix_ids == prim.object_id
            on_surface[mine] = np.minimum(on_surface[mine], np.abs(value[mine]))
        assert on_surface.max() < 1e-5
        checked += len(world)
    assert checked > 1000


def test_objects_include_the_hard_cases(scene):
    spec, out = scene
    names = [o.name for o in spec.objects]
    assert {"egg", "bowl", "plate", "red_mug", "blue_mug", "red_apple", "green_apple"} <= set(names)
    assert 8 <= len(names) <= 12
    ids = np.stack([read_track_mask(p) for p in sorted((out / "ground_truth" / "ids").glob("*.png"))])
    seen = set(np.unique(ids)) - {0}
    assert {names.index(n) + 1 for n in ("egg", "bowl", "plate")} <= seen
