"""The native EWA projection of the `cpu` backend agrees with `projection.project` in values and gradients."""

from __future__ import annotations

import pytest
import torch
from raster_scenes import look_at_camera, random_gaussians
from test_render_cpu import assert_agrees

from sadgs.render import cpu_backend
from sadgs.render.projection import project

pytestmark = pytest.mark.skipif(not cpu_backend.available(), reason="no C++ compiler: the cpu backend falls back to torch")


def projection_and_grads(fn, gaussians, viewmats, Ks, width, height, seed=0):
    inputs = {k: v.clone().requires_grad_(True) for k, v in gaussians.items()}
    proj = fn(inputs["means"], inputs["quats"], inputs["scales"], inputs["opacities"], viewmats, Ks, width, height)
    gen = torch.Generator().manual_seed(seed)
    loss = sum((t * torch.randn(t.shape, generator=gen, dtype=t.dtype)).sum() for t in (proj.means2d, proj.conics, proj.depths))
    loss.backward()
    result = {"means2d": proj.means2d, "conics": proj.conics, "depths": proj.depths, "radii": proj.radii}
    result.update({f"{k}.grad": v.grad for k, v in inputs.items() if k != "opacities"})
    return result


@pytest.mark.parametrize("n, width, height, n_cameras, seed", [(300, 37, 29, 1, 0), (500, 64, 48, 3, 1), (64, 16, 16, 2, 2)])
def test_native_projection_matches_torch(n, width, height, n_cameras, seed):
    gaussians = random_gaussians(n, seed)  # behind the camera, before the near plane, off screen, huge, degenerate
    gaussians["quats"][9] = 0.0  # a zero quaternion: F.normalize's eps branch
    gaussians["means"][10] = torch.tensor([0.0, 0.0, 0.01])  # exactly on the near plane
    gaussians["means"][11] = torch.tensor([30.0, -20.0, 2.0])  # far outside the field of view: the clamped Jacobian
    cams = [look_at_camera(width, height, offset=0.07 * i) for i in range(n_cameras)]
    viewmats, Ks = torch.stack([c[0] for c in cams]), torch.stack([c[1] for c in cams])
    expected = projection_and_grads(project, gaussians, viewmats, Ks, width, height, seed)
    actual = projection_and_grads(cpu_backend.project, gaussians, viewmats, Ks, width, height, seed)
    assert torch.equal(actual["radii"], expected["radii"])
    assert (expected["radii"] > 0).any() and (expected["radii"] == 0).any()
    for name in expected:
        if name != "radii":
            assert_agrees(actual[name], expected[name], name)


def test_native_projection_float64_gradcheck():
    gaussians = random_gaussians(12, 3, dtype=torch.float64)
    viewmat, K = look_at_camera(20, 16, torch.float64)
    fixed = gaussians["opacities"]

    def fn(means, quats, scales):
        proj = cpu_backend.project(means, quats, scales, fixed, viewmat[None], K[None], 20, 16)
        return proj.means2d, proj.conics, proj.depths

    inputs = tuple(gaussians[k].clone().requires_grad_(True) for k in ("means", "quats", "scales"))
    assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-5, rtol=1e-4)
