"""Run-to-run determinism: `set_deterministic(True)` makes the `cpu` backward sum in a fixed order, and the
`torch` backend is deterministic either way. Several threads sum the gradients of the same Gaussians, so the
scenes overlap heavily and the tests run with more than one thread."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
import torch
from raster_scenes import random_gaussians
from test_render_cpu import assert_agrees, cameras, render_and_grads

from sadgs.render import cpu_backend, deterministic, set_deterministic


@pytest.fixture
def threads() -> Iterator[None]:
    """Two torch / OpenMP threads (the contended case), restored afterwards."""
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    yield
    torch.set_num_threads(before)


@pytest.fixture
def deterministic_mode() -> Iterator[None]:
    before = deterministic()
    set_deterministic(True)
    yield
    set_deterministic(before)


def hostile_scene(n: int = 1500, width: int = 48, height: int = 40, channels: int = 17, n_cameras: int = 2) -> dict:
    """Large overlapping Gaussians (hundreds per pixel, many tiles each) plus the hard cases of `random_gaussians`."""
    gaussians = random_gaussians(n, seed=21)
    gaussians["scales"] = gaussians["scales"] * 3
    gaussians["opacities"] = gaussians["opacities"] * 0.3  # transparent: blending rarely stops, every layer counts
    values = torch.rand(n, channels, generator=torch.Generator().manual_seed(22))
    viewmats, Ks = cameras(width, height, n_cameras)
    return dict(gaussians=gaussians, values=values, viewmats=viewmats, Ks=Ks, width=width, height=height)


def gradients(backend: str, scene: dict) -> dict[str, torch.Tensor]:
    return {k: v for k, v in render_and_grads(backend, **scene).items() if k.endswith(".grad")}


def assert_bit_identical(runs: list[dict[str, torch.Tensor]]) -> None:
    for run in runs[1:]:
        for key, grad in run.items():
            assert torch.equal(grad, runs[0][key]), f"{key} differs between two backward passes"


def test_switch_round_trips(deterministic_mode):
    assert deterministic()
    set_deterministic(False)
    assert not deterministic()


@pytest.mark.skipif(not cpu_backend.available(), reason="no C++ compiler: the cpu backend falls back to torch")
def test_cpu_backward_is_bit_identical_in_deterministic_mode(threads, deterministic_mode):
    scene = hostile_scene()
    assert_bit_identical([gradients("cpu", scene) for _ in range(6)])


@pytest.mark.skipif(not cpu_backend.available(), reason="no C++ compiler: the cpu backend falls back to torch")
@pytest.mark.parametrize("n_threads, width, height", [(2, 48, 40), (5, 48, 40), (3, 16, 16)])
def test_cpu_deterministic_backward_matches_torch(deterministic_mode, n_threads, width, height):
    """The static split of the tiles is exact, with more threads than cores and with more threads than tiles."""
    before = torch.get_num_threads()
    torch.set_num_threads(n_threads)
    try:
        scene = hostile_scene(width=width, height=height)
        got = gradients("cpu", scene)
    finally:
        torch.set_num_threads(before)
    ref = gradients("torch", scene)
    for key in ref:
        assert_agrees(got[key], ref[key], key)


def test_torch_backward_is_bit_identical(threads):
    scene = hostile_scene(n=600, width=32, height=24)
    assert_bit_identical([gradients("torch", scene) for _ in range(3)])
