"""camera_tensors / render_gaussians, and gsplat's DefaultStrategy driven by our meta."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from raster_scenes import look_at_camera, random_gaussians

from sadgs.gaussians.model import Gaussians, rgb_to_sh0
from sadgs.render import camera_tensors, rasterize, render_gaussians
from sadgs.scene.types import Camera


def make_cameras(width=24, height=20, count=2):
    cams = []
    for i in range(count):
        viewmat, K = look_at_camera(width, height, torch.float64, offset=0.05 * i)
        cams.append(Camera(f"{i:03d}.png", K.numpy(), viewmat.numpy(), width, height, Path(f"{i:03d}.png")))
    return cams


def make_model(n=40, degree=1, features=4):
    g = random_gaussians(n, 4, torch.float32, hard_cases=False)
    gen = torch.Generator().manual_seed(5)
    return Gaussians(
        means=g["means"],
        quats=g["quats"],
        log_scales=torch.log(g["scales"]),
        logit_opacities=torch.logit(g["opacities"]),
        sh0=rgb_to_sh0(torch.rand(n, 1, 3, generator=gen)),
        shN=0.1 * torch.randn(n, (degree + 1) ** 2 - 1, 3, generator=gen),
        features=torch.randn(n, features, generator=gen),
    )


def test_camera_tensors_are_float32_stacks():
    cams = make_cameras()
    viewmats, Ks = camera_tensors(cams, "cpu")
    assert viewmats.shape == (2, 4, 4) and Ks.shape == (2, 3, 3) and viewmats.dtype == torch.float32
    np.testing.assert_allclose(viewmats[1].numpy(), cams[1].world_to_camera, rtol=1e-6)


def test_render_gaussians_applies_activations():
    cams = make_cameras()
    g = make_model()
    viewmats, Ks = camera_tensors(cams, "cpu")
    rgb = render_gaussians(g, cams, background=(1.0, 1.0, 1.0), backend="torch")
    direct = rasterize(
        g.means, g.quats, torch.exp(g.log_scales), torch.sigmoid(g.logit_opacities), g.sh_coeffs(), viewmats, Ks, 24, 20,
        sh_degree=1, backgrounds=torch.ones(2, 3), backend="torch",
    )
    torch.testing.assert_close(rgb.colors, direct.colors)
    feats = render_gaussians(g, cams, channels="features", backend="torch")
    assert feats.colors.shape == (2, 20, 24, 4)
    dc_only = render_gaussians(g, cams, sh_degree=0, backend="torch")
    assert not torch.allclose(dc_only.colors, rgb.colors)
    with pytest.raises(ValueError, match="one image size"):
        render_gaussians(g, make_cameras(24, 20, 1) + make_cameras(16, 16, 1), backend="torch")


@pytest.mark.parametrize("backend", ["torch", "cpu"])
def test_pixel_scale_renders_the_trained_image_sampled_more_finely(backend):
    """At 3× the resolution, pixel (3i+1, 3j+1) has the centre of pixel (i, j): with the low-pass scaled by 3²
    it must see exactly the trained image; with the unscaled 0.3 px² filter it does not."""
    from sadgs.evaluation.run_eval import camera_at_size

    camera = make_cameras(24, 20, 1)[0]
    model = make_model(features=4)
    coarse = render_gaussians(model, [camera], channels="features", backend=backend).colors[0]
    fine_camera = camera_at_size(camera, 60, 72)
    fine = render_gaussians(model, [fine_camera], channels="features", backend=backend, pixel_scale=3.0).colors[0]
    torch.testing.assert_close(fine[1::3, 1::3], coarse, atol=2e-5, rtol=1e-4)
    unscaled = render_gaussians(model, [fine_camera], channels="features", backend=backend).colors[0]
    assert (unscaled[1::3, 1::3] - coarse).abs().max() > 1e-2



@pytest.mark.parametrize("backend", ["torch", "cpu"])
def test_gsplat_default_strategy_runs_on_our_meta(backend):
    strategy_module = pytest.importorskip("gsplat.strategy")
    cams = make_cameras()
    g = make_model(n=60)
    params = torch.nn.ParameterDict(
        {
            "means": g.means, "quats": g.quats, "scales": g.log_scales, "opacities": g.logit_opacities,
            "sh0": g.sh0, "shN": g.shN, "features": g.features,
        }
    )
    optimizers = {k: torch.optim.Adam([{"params": [v], "lr": 1e-3, "name": k}]) for k, v in params.items()}
    strategy = strategy_module.DefaultStrategy(refine_start_iter=0, refine_every=1, grow_grad2d=1e-12, verbose=False)
    strategy.check_sanity(params, optimizers)
    state = strategy.initialize_state(scene_scale=1.0)
    viewmats, Ks = camera_tensors(cams, "cpu")
    for step in range(2):
        out = rasterize(
            params["means"], params["quats"], torch.exp(params["scales"]), torch.sigmoid(params["opacities"]),
            torch.cat([params["sh0"], params["shN"]], 1), viewmats, Ks, 24, 20, sh_degree=1, backend=backend,
        )
        strategy.step_pre_backward(params, optimizers, state, step, out.meta)
        out.colors.mean().backward()
        strategy.step_post_backward(params, optimizers, state, step, out.meta, packed=False)
    assert params["means"].shape[0] > 60  # every visible Gaussian had a gradient above the tiny threshold
    assert params["features"].shape[0] == params["means"].shape[0]
