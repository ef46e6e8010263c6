"""The pure-PyTorch reference rasterizer: brute-force agreement, gradcheck, gsplat's conventions, edge cases."""

from __future__ import annotations

import math

import pytest
import torch
from raster_scenes import look_at_camera, random_gaussians

from sadgs.render import camera_centres, rasterize
from sadgs.render.projection import project, tile_ranges
from sadgs.render.sh import sh_bases, sh_to_color


def brute_force(means2d, conics, opacities, values, radii, depths, width, height):
    """Per-pixel sequential 3DGS blending in plain Python floats (gsplat's rule, same tile membership)."""
    tiles_x, tiles_y = math.ceil(width / 16), math.ceil(height / 16)
    boxes = tile_ranges(means2d, radii, 16, tiles_x, tiles_y).tolist()
    order = torch.argsort(depths, stable=True).tolist()
    m, cn, op, vals = means2d.tolist(), conics.tolist(), opacities.tolist(), values.tolist()
    out = torch.zeros(height, width, values.shape[1] + 1, dtype=torch.float64)
    for y in range(height):
        for x in range(width):
            transmittance, acc = 1.0, [0.0] * (values.shape[1] + 1)
            for i in order:
                x0, x1, y0, y1 = boxes[i]
                if not (x0 <= x // 16 < x1 and y0 <= y // 16 < y1):
                    continue
                dx, dy = m[i][0] - (x + 0.5), m[i][1] - (y + 0.5)
                sigma = 0.5 * (cn[i][0] * dx * dx + cn[i][2] * dy * dy) + cn[i][1] * dx * dy
                alpha = min(0.999, op[i] * math.exp(-sigma))
                if sigma < 0 or alpha < 1 / 255:
                    continue
                after = transmittance * (1 - alpha)
                if after <= 1e-4:
                    break
                weight = alpha * transmittance
                for d, v in enumerate(vals[i]):
                    acc[d] += weight * v
                acc[-1] += weight
                transmittance = after
            out[y, x] = torch.tensor(acc, dtype=torch.float64)
    return out


def scene(n, seed, width, height, channels, dtype=torch.float64, cameras=1):
    g = random_gaussians(n, seed, dtype)
    cams = [look_at_camera(width, height, dtype, offset=0.07 * i) for i in range(cameras)]
    viewmats = torch.stack([c[0] for c in cams])
    Ks = torch.stack([c[1] for c in cams])
    values = torch.rand(n, channels, generator=torch.Generator().manual_seed(seed + 1), dtype=dtype)
    return g, values, viewmats, Ks


def test_torch_backend_matches_brute_force_blending():
    width, height = 21, 18
    g, values, viewmats, Ks = scene(24, 3, width, height, 2)
    g["opacities"][8:12] = 0.995  # opaque layers so some pixels hit the transmittance stop
    out = rasterize(g["means"], g["quats"], g["scales"], g["opacities"], values, viewmats, Ks, width, height, backend="torch")
    proj = project(g["means"], g["quats"], g["scales"], g["opacities"], viewmats, Ks, width, height)
    ref = brute_force(proj.means2d[0], proj.conics[0], g["opacities"], values, proj.radii[0], proj.depths[0], width, height)
    torch.testing.assert_close(out.colors[0], ref[..., :2], rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(out.alpha[0, ..., 0], ref[..., 2], rtol=1e-10, atol=1e-12)
    assert (out.alpha > 0.99).any() and (out.alpha < 0.5).any()


def test_depth_and_background_follow_gsplat():
    width, height = 20, 17
    g, values, viewmats, Ks = scene(30, 5, width, height, 3)
    bg = torch.tensor([[0.2, 0.5, 0.9]], dtype=torch.float64)
    plain = rasterize(g["means"], g["quats"], g["scales"], g["opacities"], values, viewmats, Ks, width, height, backend="torch")
    with_bg = rasterize(
        g["means"], g["quats"], g["scales"], g["opacities"], values, viewmats, Ks, width, height, backgrounds=bg, backend="torch"
    )
    torch.testing.assert_close(with_bg.colors, plain.colors + bg[:, None, None, :] * (1 - plain.alpha))
    proj = project(g["means"], g["quats"], g["scales"], g["opacities"], viewmats, Ks, width, height)
    depth_as_value = rasterize(
        g["means"], g["quats"], g["scales"], g["opacities"], proj.depths[0][:, None], viewmats, Ks, width, height, backend="torch"
    )
    torch.testing.assert_close(plain.depth, depth_as_value.colors / plain.alpha.clamp_min(1e-10))


def test_projection_matches_gsplat_torch_reference():
    _torch_impl = pytest.importorskip("gsplat.cuda._torch_impl")
    width, height = 40, 30
    g, _, viewmats, Ks = scene(60, 7, width, height, 1, dtype=torch.float64, cameras=2)
    ours = project(g["means"], g["quats"], g["scales"], g["opacities"], viewmats, Ks, width, height)
    covars, _ = _torch_impl._quat_scale_to_covar_preci(g["quats"], g["scales"], compute_preci=False)
    radii, means2d, depths, conics, _ = _torch_impl._fully_fused_projection(g["means"], covars, viewmats, Ks, width, height)
    valid = (ours.radii > 0).all(-1)
    assert valid.sum() > 50 and not valid[:, [0, 1, 5, 6]].any()
    torch.testing.assert_close(ours.means2d[valid], means2d[valid])
    torch.testing.assert_close(ours.conics[valid], conics[valid])
    torch.testing.assert_close(ours.depths, depths)
    # gsplat's CUDA kernel (what rasterization() runs) tightens the 3.33-sigma box by the opacity.
    assert (ours.radii <= radii).all() and (ours.radii[valid] > 0).all()


def test_sh_matches_gsplat_and_is_orthonormal():
    _torch_impl = pytest.importorskip("gsplat.cuda._torch_impl")
    gen = torch.Generator().manual_seed(0)
    dirs = torch.randn(50, 3, generator=gen, dtype=torch.float64)
    coeffs = torch.randn(50, 16, 3, generator=gen, dtype=torch.float64)
    for degree in range(4):
        expected = torch.clamp_min(_torch_impl._spherical_harmonics(degree, dirs, coeffs) + 0.5, 0)
        torch.testing.assert_close(sh_to_color(degree, coeffs, dirs), expected)
    samples = torch.nn.functional.normalize(torch.randn(400_000, 3, generator=gen, dtype=torch.float64), dim=-1)
    bases = sh_bases(3, samples)
    gram = 4 * math.pi * bases.T @ bases / samples.shape[0]
    torch.testing.assert_close(gram, torch.eye(16, dtype=torch.float64), atol=0.02, rtol=0)


def test_sh_values_use_the_view_direction_from_the_camera_centre():
    width, height = 16, 16
    g, _, viewmats, Ks = scene(12, 9, width, height, 1)
    sh = torch.randn(12, 4, 3, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    out = rasterize(g["means"], g["quats"], g["scales"], g["opacities"], sh, viewmats, Ks, width, height, sh_degree=1, backend="torch")
    colors = sh_to_color(1, sh, g["means"] - camera_centres(viewmats)[0])
    direct = rasterize(g["means"], g["quats"], g["scales"], g["opacities"], colors, viewmats, Ks, width, height, backend="torch")
    torch.testing.assert_close(out.colors, direct.colors)
    torch.testing.assert_close(camera_centres(viewmats)[0], torch.linalg.inv(viewmats[0])[:3, 3])


def test_gradcheck_float64():
    width, height = 12, 10
    n = 5
    gen = torch.Generator().manual_seed(11)
    means = torch.cat([(torch.rand(n, 2, generator=gen) - 0.5) * 0.6, 2 + torch.rand(n, 1, generator=gen)], 1).double()
    quats = torch.randn(n, 4, generator=gen).double()
    scales = (0.1 + 0.1 * torch.rand(n, 3, generator=gen)).double()
    opacities = (0.3 + 0.5 * torch.rand(n, generator=gen)).double()
    values = torch.rand(2, n, 2, generator=gen).double()
    viewmats = torch.stack([look_at_camera(width, height, torch.float64, 0.0)[0], look_at_camera(width, height, torch.float64, 0.05)[0]])
    Ks = torch.stack([look_at_camera(width, height, torch.float64)[1]] * 2)
    bg = torch.rand(2, 2, generator=gen).double()

    def run(means, quats, scales, opacities, values):
        out = rasterize(means, quats, scales, opacities, values, viewmats, Ks, width, height, backgrounds=bg, backend="torch")
        return out.colors, out.depth, out.alpha

    inputs = [t.clone().requires_grad_(True) for t in (means, quats, scales, opacities, values)]
    assert torch.autograd.gradcheck(run, inputs, eps=1e-6, atol=1e-6, rtol=1e-4)


def test_means2d_gradient_is_readable_and_empty_scene_renders_background():
    width, height = 20, 20
    g, values, viewmats, Ks = scene(15, 1, width, height, 3, dtype=torch.float32)
    means = g["means"].requires_grad_(True)
    out = rasterize(means, g["quats"], g["scales"], g["opacities"], values, viewmats, Ks, width, height, backend="torch")
    out.meta["means2d"].retain_grad()
    out.colors.sum().backward()
    grad = out.meta["means2d"].grad
    visible = (out.meta["radii"] > 0).all(-1)
    assert grad.shape == (1, 15, 2) and grad[visible].abs().sum() > 0 and (grad[~visible] == 0).all()
    assert out.meta["radii"].dtype == torch.int32 and out.meta["n_cameras"] == 1 and out.meta["gaussian_ids"] is None

    empty = torch.zeros(0, 3, requires_grad=True)
    bg = torch.tensor([[0.1, 0.2, 0.3]])
    out = rasterize(
        empty, torch.zeros(0, 4), torch.zeros(0, 3), torch.zeros(0), torch.zeros(0, 3), viewmats, Ks, 7, 5, backgrounds=bg, backend="torch"
    )
    assert out.colors.shape == (1, 5, 7, 3) and (out.alpha == 0).all() and (out.depth == 0).all()
    torch.testing.assert_close(out.colors, bg[:, None, None, :].expand(1, 5, 7, 3))
    assert out.meta["means2d"].shape == (1, 0, 2)


def test_bad_shapes_and_backends_are_reported():
    from sadgs.errors import SadgsError

    g, values, viewmats, Ks = scene(10, 0, 16, 16, 3, dtype=torch.float32)
    with pytest.raises(ValueError, match="quats"):
        rasterize(g["means"], g["quats"][:, :3], g["scales"], g["opacities"], values, viewmats, Ks, 16, 16)
    with pytest.raises(ValueError, match="backgrounds"):
        rasterize(g["means"], g["quats"], g["scales"], g["opacities"], values, viewmats, Ks, 16, 16, backgrounds=torch.zeros(1, 4))
    with pytest.raises(SadgsError, match="unknown rasterizer backend"):
        rasterize(g["means"], g["quats"], g["scales"], g["opacities"], values, viewmats, Ks, 16, 16, backend="vulkan")
    with pytest.raises(SadgsError, match="CUDA"):
        rasterize(g["means"], g["quats"], g["scales"], g["opacities"], values, viewmats, Ks, 16, 16, backend="gsplat")
