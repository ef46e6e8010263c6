"""The viewer's browser-free logic: splat arrays from Gaussians, recolouring by a query, click picking,
camera poses, and the port/host checks of `sadgs view`."""

from __future__ import annotations

import math
import socket
from pathlib import Path

import numpy as np
import pytest
import torch

from sadgs.errors import SadgsError
from sadgs.gaussians.model import Gaussians, rgb_to_sh0
from sadgs.scene.types import Camera
from sadgs.viewer.app import check_port, is_loopback, url
from sadgs.viewer.cameras import PULL_BACK, browser_camera, initial_view, pose, project, up_direction, vertical_fov
from sadgs.viewer.splats import (DIM_OPACITY, HIGHLIGHT, SplatArrays, normalised, pick, recolour, rgba_words,
                                 splat_arrays, to_uint8)


def toy_splats(n: int = 6) -> SplatArrays:
    rng = np.random.default_rng(0)
    return SplatArrays(
        centers=rng.normal(size=(n, 3)).astype(np.float32),
        covariances=np.tile(np.eye(3, dtype=np.float32) * 0.01, (n, 1, 1)),
        rgbs=rng.uniform(size=(n, 3)).astype(np.float32),
        opacities=np.full((n, 1), 0.8, np.float32),
        radii=np.full(n, 0.1, np.float32),
    )


def test_splat_arrays_activate_colour_opacity_and_covariance():
    rgb = torch.tensor([[0.2, 0.5, 0.9], [1.0, 0.0, 0.3]])
    scales = torch.tensor([[0.1, 0.2, 0.3], [0.05, 0.05, 0.05]])
    quats = torch.tensor([[math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)], [1.0, 0.0, 0.0, 0.0]])
    g = Gaussians(means=torch.tensor([[0.0, 1.0, 2.0], [3.0, 4.0, 5.0]]), quats=quats, log_scales=scales.log(),
                  logit_opacities=torch.logit(torch.tensor([0.25, 0.9])), sh0=rgb_to_sh0(rgb)[:, None, :],
                  shN=torch.zeros(2, 3, 3))
    s = splat_arrays(g)
    np.testing.assert_allclose(s.rgbs, rgb.numpy(), atol=1e-6)
    np.testing.assert_allclose(s.opacities[:, 0], [0.25, 0.9], atol=1e-6)
    np.testing.assert_allclose(s.radii, [0.3, 0.05], atol=1e-6)
    # a 90° turn about z swaps the x and y variances
    np.testing.assert_allclose(np.diag(s.covariances[0]), [0.04, 0.01, 0.09], atol=1e-6)
    assert s.centers.dtype == np.float32 and s.covariances.shape == (2, 3, 3)


def test_matches_mode_changes_only_the_matches_colour_and_fades_the_rest():
    s = toy_splats()
    relevancy = np.array([0.1, 0.7, 0.5, 0.9, 0.6, 0.2], np.float32)
    rgbs, opacities = recolour(s, relevancy, 0.6, "matches")
    matched = relevancy > 0.6  # 0.6 itself is not above the threshold
    assert matched.tolist() == [False, True, False, True, False, False]
    np.testing.assert_array_equal(rgbs[~matched], s.rgbs[~matched])
    assert np.all(np.abs(rgbs[matched] - s.rgbs[matched]).max(axis=1) > 0.05)
    assert np.all(np.abs(rgbs[matched] - HIGHLIGHT) < np.abs(s.rgbs[matched] - HIGHLIGHT) + 1e-6)
    np.testing.assert_allclose(opacities[~matched], s.opacities[~matched] * DIM_OPACITY)
    np.testing.assert_array_equal(opacities[matched], s.opacities[matched])
    assert s.rgbs is not rgbs and np.all(s.opacities == 0.8)  # the scene's own arrays are untouched


def test_without_a_query_the_scene_keeps_its_colours():
    s = toy_splats()
    rgbs, opacities = recolour(s, None, 0.5, "matches")
    assert rgbs is s.rgbs and opacities is s.opacities


def test_relevancy_mode_is_a_min_max_turbo_map_over_the_visible_gaussians():
    s = toy_splats(4)
    relevancy = np.array([0.45, 0.55, 0.65, 0.0], np.float32)
    visible = np.array([True, True, True, False])
    np.testing.assert_allclose(normalised(relevancy, visible), [0.0, 0.5, 1.0, 0.0], atol=1e-6)
    rgbs, opacities = recolour(s, relevancy, 0.5, "relevancy", visible)
    assert rgbs[0, 2] > rgbs[0, 0]  # turbo: low is blue
    assert rgbs[2, 0] > rgbs[2, 2]  # high is red
    np.testing.assert_array_equal(opacities, s.opacities)
    with pytest.raises(ValueError, match="colour mode"):
        recolour(s, relevancy, 0.5, "sparkle")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="shape"):
        recolour(s, relevancy[:2], 0.5, "matches")


def test_pick_returns_the_first_gaussian_along_the_ray():
    s = toy_splats(4)
    s.centers[:] = [[0, 0, 5], [0, 0, 2], [0.5, 0, 1], [0, 0, -1]]  # behind the origin: never picked
    s.radii[:] = 0.1
    assert pick(s, np.zeros(3), np.array([0, 0, 3.0])) == 1
    assert pick(s, np.zeros(3), np.array([0, 0, 1.0]), eligible=np.array([True, False, True, True])) == 0
    assert pick(s, np.zeros(3), np.array([0.5, 0, 1.0])) == 2  # straight through index 2
    assert pick(s, np.zeros(3), np.array([0.2, 0, 1.0])) is None  # passes 0.29 from index 2: more than 2σ
    assert pick(s, np.zeros(3), np.array([0, 1.0, 0])) is None


def test_rgba_words_are_viser_buffer_bytes():
    rgbs = np.array([[1.0, 0.5, 0.0]], np.float32)
    opacities = np.array([[0.2]], np.float32)
    word = rgba_words(rgbs, opacities)
    assert word.dtype == np.uint32 and word.view(np.uint8).tolist() == [255, 128, 0, 51]
    assert to_uint8(np.array([0.999, 1.2, -0.1])).tolist() == [255, 255, 0]


def orbit_camera(name: str, eye: np.ndarray, target: np.ndarray, up=np.array([0.0, 0.0, 1.0])) -> Camera:
    """An OpenCV camera at `eye` looking at `target` (x right, y down, z forward)."""
    forward = (target - eye) / np.linalg.norm(target - eye)
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    c2w = np.eye(4)
    c2w[:3, :3] = np.stack([right, down, forward], axis=1)
    c2w[:3, 3] = eye
    K = np.array([[100.0, 0, 80], [0, 100.0, 60], [0, 0, 1]])
    return Camera(name=name, K=K, world_to_camera=np.linalg.inv(c2w), width=160, height=120, image_path=Path(name))


def test_camera_pose_up_direction_and_first_view():
    cams = [orbit_camera(f"{i}.png", np.array([3 * math.cos(a), 3 * math.sin(a), 2.0]), np.zeros(3))
            for i, a in enumerate(np.linspace(0, 2 * math.pi, 8, endpoint=False))]
    up = up_direction(cams)
    np.testing.assert_allclose(up, [0, 0, 1], atol=1e-9)
    wxyz, position = pose(cams[0])
    np.testing.assert_allclose(position, [3, 0, 2], atol=1e-9)
    again = browser_camera(wxyz, position, vertical_fov(cams[0]), 160 / 120, 160)
    np.testing.assert_allclose(again.world_to_camera, cams[0].world_to_camera, atol=1e-9)
    np.testing.assert_allclose(again.K, cams[0].K, atol=1e-9)
    assert vertical_fov(cams[0]) == pytest.approx(2 * math.atan(60 / 100))
    centers = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [100.0, 100.0, 100.0]], np.float32)
    view = initial_view(cams, centers, np.array([True, True, False]))
    np.testing.assert_allclose(view.look_at, [0.05, 0, 0], atol=1e-6)
    np.testing.assert_allclose(view.position, np.array([0.05, 0, 0]) + PULL_BACK * np.array([2.95, 0, 2]), atol=1e-6)
    xy, z = project(cams[0], np.zeros((1, 3)))
    np.testing.assert_allclose(xy[0], [80, 60], atol=1e-6)
    assert z[0] == pytest.approx(math.sqrt(13))


def test_port_in_use_and_bad_host_are_one_line_errors():
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen(1)
        port = taken.getsockname()[1]
        with pytest.raises(SadgsError, match=rf"--port {port}: 127.0.0.1:{port} is already in use .*--port {port + 1}"):
            check_port("127.0.0.1", port)
    with pytest.raises(SadgsError, match="not a TCP port"):
        check_port("127.0.0.1", 70000)
    with pytest.raises(SadgsError, match="--host no-such-host.invalid"):
        check_port("no-such-host.invalid", 8080)
    assert is_loopback("127.0.0.1") and is_loopback("localhost") and is_loopback("::1")
    assert not is_loopback("0.0.0.0") and not is_loopback("192.168.1.5")
    assert url("127.0.0.1", 8080) == "http://127.0.0.1:8080/" and url("::1", 80) == "http://[::1]:80/"
