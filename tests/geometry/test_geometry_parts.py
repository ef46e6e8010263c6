"""Geometry building blocks that need no rasterizer: SSIM, init, LR schedule, image budget, densify cap."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from sadgs.config import DataConfig, DensifyConfig, GeometryConfig
from sadgs.errors import SadgsError
from sadgs.gaussians.model import SH_C0
from sadgs.geometry.densify import make_strategy, reset_opacity, reset_opacity_due
from sadgs.geometry.images import ImageCache
from sadgs.geometry.init import gaussians_from_points, knn_log_scales, random_points_in_view, seed_points
from sadgs.geometry.metrics import psnr, ssim
from sadgs.geometry.trainer import active_sh_degree, means_lr
from sadgs.synthetic.views import look_at as world_to_camera_looking_at
from sadgs.scene.types import Camera, Scene


def _ssim_2d_reference(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """3DGS's formulation: one 2-D 11x11 Gaussian window, zero padding, per channel."""
    x = torch.arange(11, dtype=torch.float64) - 5
    g = torch.exp(-(x**2) / (2 * 1.5**2))
    g = g / g.sum()
    window = (g[:, None] @ g[None, :]).expand(3, 1, 11, 11).to(a.dtype)
    a, b = a.permute(2, 0, 1)[None], b.permute(2, 0, 1)[None]
    conv = lambda t: F.conv2d(t, window, padding=5, groups=3)  # noqa: E731
    mu1, mu2 = conv(a), conv(b)
    s11, s22, s12 = conv(a * a) - mu1**2, conv(b * b) - mu2**2, conv(a * b) - mu1 * mu2
    c1, c2 = 0.01**2, 0.03**2
    return (((2 * mu1 * mu2 + c1) * (2 * s12 + c2)) / ((mu1**2 + mu2**2 + c1) * (s11 + s22 + c2))).mean()


def test_ssim_matches_the_2d_window_and_is_one_for_identical_images():
    gen = torch.Generator().manual_seed(0)
    a = torch.rand(23, 31, 3, generator=gen, dtype=torch.float64)
    b = (a + 0.1 * torch.randn(23, 31, 3, generator=gen, dtype=torch.float64)).clamp(0, 1)
    assert ssim(a, b).item() == pytest.approx(_ssim_2d_reference(a, b).item(), abs=1e-12)
    assert ssim(a, a).item() == pytest.approx(1.0, abs=1e-9)
    c = (a + 0.3 * torch.randn(23, 31, 3, generator=gen, dtype=torch.float64)).clamp(0, 1)
    assert ssim(a, c).item() < ssim(a, b).item() < 0.99
    x = a.float().clone().requires_grad_(True)
    (1 - ssim(x, b.float())).backward()
    assert x.grad is not None and torch.isfinite(x.grad).all() and x.grad.abs().sum() > 0


def test_psnr_of_known_error():
    a = torch.zeros(4, 4, 3)
    assert psnr(a + 0.1, a) == pytest.approx(20.0, abs=1e-4)


def test_knn_log_scale_is_log_rms_distance_to_three_neighbours():
    points = np.array([[0, 0, 0], [1, 0, 0], [0, 2, 0], [0, 0, 3], [10, 10, 10]], dtype=np.float32)
    scales = knn_log_scales(points, k=3)
    assert scales[0] == pytest.approx(0.5 * math.log((1 + 4 + 9) / 3), rel=1e-5)
    # Duplicates get the floor, not log(0).
    assert np.isfinite(knn_log_scales(np.zeros((4, 3), dtype=np.float32))).all()


def _camera(name: str, center: np.ndarray, look_at: np.ndarray, size=(32, 24)) -> Camera:
    w2c = world_to_camera_looking_at(center, look_at)
    K = np.array([[30.0, 0, size[0] / 2], [0, 30.0, size[1] / 2], [0, 0, 1]])
    return Camera(name=name, K=K, world_to_camera=w2c, width=size[0], height=size[1], image_path=Path(name))


def _scene(points=None, colors=None) -> Scene:
    cams = [_camera(f"{i:02d}.png", np.array([4 * math.cos(a), 4 * math.sin(a), 1.0]), np.zeros(3))
            for i, a in enumerate(np.linspace(0, 2 * math.pi, 6, endpoint=False))]
    return Scene(root=Path("scene"), format="colmap", cameras=cams, points=points, point_colors=colors,
                 center=np.zeros(3), extent=4.4)


def test_init_from_sparse_points_is_the_3dgs_init():
    points = np.random.default_rng(0).normal(size=(50, 3)).astype(np.float32)
    colors = np.random.default_rng(1).integers(0, 256, size=(50, 3)).astype(np.uint8)
    chosen = seed_points(_scene(points, colors), GeometryConfig(init="sparse"), DataConfig(), images=None)
    assert chosen.report["method"] == "sparse" and np.array_equal(chosen.colors, colors)
    g = gaussians_from_points(chosen.points, chosen.colors / 255.0, sh_degree=3, init_opacity=0.1, knn=3)
    g.validate()
    assert torch.equal(g.means, torch.from_numpy(points))
    assert torch.allclose(torch.sigmoid(g.logit_opacities), torch.full((50,), 0.1))
    assert torch.equal(g.quats, torch.tensor([[1.0, 0, 0, 0]]).expand(50, 4))
    assert torch.allclose(g.sh0[:, 0] * SH_C0 + 0.5, torch.from_numpy(colors / 255.0).float(), atol=1e-6)
    assert g.shN.shape == (50, 15, 3) and g.shN.abs().sum() == 0
    assert torch.allclose(g.log_scales[:, 0], g.log_scales[:, 2])


def test_random_init_points_are_seen_by_a_camera():
    scene = _scene()
    pts = random_points_in_view(scene, 500, np.random.default_rng(0))
    assert pts.shape == (500, 3)
    from sadgs.geometry.init import _visible_in_any

    assert _visible_in_any(pts.astype(np.float64), scene.cameras).all()
    chosen = seed_points(scene, GeometryConfig(init="random", init_random_points=200), DataConfig(), images=None)
    assert chosen.points.shape == (200, 3) and chosen.report == {"method": "random", "points": 200}
    assert _visible_in_any(chosen.points.astype(np.float64), scene.cameras).all()
    with pytest.raises(SadgsError, match="init-random-points"):
        seed_points(scene, GeometryConfig(init="random", init_random_points=0), DataConfig(), images=None)


def test_means_lr_decays_exponentially_from_start_to_final_times_extent():
    cfg = GeometryConfig(iterations=1000)
    assert means_lr(cfg, 2.0, 0) == pytest.approx(2 * 1.6e-4)
    assert means_lr(cfg, 2.0, 1000) == pytest.approx(2 * 1.6e-6)
    assert means_lr(cfg, 2.0, 500) == pytest.approx(2 * 1.6e-5)  # geometric midpoint
    assert active_sh_degree(cfg, 0) == 0 and active_sh_degree(cfg, 2500) == 2 and active_sh_degree(cfg, 9999) == 3


def test_image_cache_refuses_a_scene_over_budget_with_the_downscale_hint():
    scene = _scene()
    with pytest.raises(SadgsError, match=r"--data.downscale \d"):
        ImageCache(scene.cameras, max_cache_gb=1e-6, scene_root=scene.root)


def _params(n: int) -> tuple[torch.nn.ParameterDict, dict]:
    gen = torch.Generator().manual_seed(0)
    params = torch.nn.ParameterDict({
        "means": torch.nn.Parameter(torch.randn(n, 3, generator=gen)),
        "quats": torch.nn.Parameter(torch.tensor([[1.0, 0, 0, 0]]).repeat(n, 1)),
        "scales": torch.nn.Parameter(torch.full((n, 3), math.log(0.5))),
        "opacities": torch.nn.Parameter(torch.logit(torch.full((n,), 0.5))),
        "sh0": torch.nn.Parameter(torch.zeros(n, 1, 3)),
        "shN": torch.nn.Parameter(torch.zeros(n, 3, 3)),
    })
    optimizers = {k: torch.optim.Adam([{"params": [p], "lr": 1e-3, "name": k}]) for k, p in params.items()}
    return params, optimizers


def test_densify_cap_grows_only_the_largest_gradients():
    n = 10
    params, optimizers = _params(n)
    cfg = DensifyConfig(refine_start_iter=0, refine_every=1, reset_every=1000, max_gaussians=13, grow_grad2d=1e-3)
    strategy = make_strategy(cfg)
    state = strategy.initialize_state(scene_scale=1.0)
    # Screen-space gradients (after gsplat's ×width/2 normalisation, width = height = 2): Gaussian i gets i·1e-3.
    means2d = torch.zeros(1, n, 2, requires_grad=True)
    means2d.grad = torch.zeros(1, n, 2)
    means2d.grad[0, :, 0] = torch.arange(n) * 1e-3
    info = {"means2d": means2d, "radii": torch.ones(1, n, 2, dtype=torch.int32), "width": 2, "height": 2,
            "n_cameras": 1, "gaussian_ids": None}
    before = params["means"].detach().clone()
    strategy.step_post_backward(params, optimizers, state, step=1, info=info)
    # 8 candidates (i = 2..9) pass 1e-3, but room for 3: the three largest (large scale → split) grow.
    assert len(params["means"]) == 13
    assert torch.equal(params["means"][:7], before[:7])  # the 7 smallest stay, 7, 8, 9 were split in two
    assert all(opt.param_groups[0]["params"][0] is params[k] for k, opt in optimizers.items())


def test_opacity_reset_fires_within_the_refine_window_only():
    cfg = DensifyConfig(reset_every=300, refine_stop_iter=1000, prune_opa=0.005)
    assert [s for s in range(0, 2000) if reset_opacity_due(cfg, s)] == [300, 600, 900]
    params, optimizers = _params(4)
    reset_opacity(params, optimizers, {}, cfg)
    assert torch.allclose(torch.sigmoid(params["opacities"]), torch.full((4,), 0.01))
