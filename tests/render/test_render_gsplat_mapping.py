"""The gsplat backend's argument and output mapping, checked without CUDA."""

from __future__ import annotations

import inspect

import pytest
import torch

from sadgs.render import gsplat_backend, resolve_backend


def test_kwargs_are_gsplat_parameters_with_our_conventions():
    gsplat = pytest.importorskip("gsplat")
    t = torch.zeros(3, 3)
    kwargs = gsplat_backend.gsplat_kwargs(
        t, t, t, t, t, torch.eye(4)[None], torch.eye(3)[None], 64, 48, sh_degree=2, backgrounds=None,
        near_plane=0.05, far_plane=100.0, eps2d=0.3,
    )
    accepted = set(inspect.signature(gsplat.rasterization).parameters)
    assert set(kwargs) <= accepted, set(kwargs) - accepted
    assert kwargs["packed"] is False and kwargs["render_mode"] == "RGB+ED" and kwargs["rasterize_mode"] == "classic"
    assert kwargs["colors"] is t and kwargs["sh_degree"] == 2 and kwargs["tile_size"] == 16
    assert (kwargs["width"], kwargs["height"], kwargs["near_plane"]) == (64, 48, 0.05)


def test_outputs_split_depth_and_keep_the_strategy_keys():
    colors = torch.arange(2 * 4 * 5 * 4, dtype=torch.float32).reshape(2, 4, 5, 4)
    alphas = torch.rand(2, 4, 5, 1)
    meta = {
        "means2d": torch.zeros(2, 7, 2), "radii": torch.ones(2, 7, 2, dtype=torch.int32), "depths": torch.ones(2, 7),
        "conics": torch.zeros(2, 7, 3), "width": 5, "height": 4, "tile_size": 16, "n_cameras": 2,
        "gaussian_ids": None, "isect_ids": torch.zeros(3),
    }
    rgb, depth, alpha, out_meta = gsplat_backend.split_outputs(colors, alphas, meta)
    assert torch.equal(rgb, colors[..., :3]) and torch.equal(depth, colors[..., 3:]) and alpha is alphas
    assert out_meta["means2d"] is meta["means2d"] and out_meta["radii"] is meta["radii"]
    assert {"width", "height", "n_cameras", "gaussian_ids"} <= set(out_meta) and out_meta["backend"] == "gsplat"


def test_auto_picks_gsplat_only_for_cuda_float32():
    expected_cuda = "gsplat" if gsplat_backend.available() else "torch"
    assert resolve_backend("auto", torch.device("cuda"), torch.float32) == expected_cuda
    assert resolve_backend("auto", torch.device("cuda"), torch.float64) == "torch"
    assert resolve_backend("auto", torch.device("cpu"), torch.float32) in ("cpu", "torch")
    assert resolve_backend("torch", torch.device("cpu"), torch.float32) == "torch"
