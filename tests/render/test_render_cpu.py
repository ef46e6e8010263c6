"""The native `cpu` backend agrees with the `torch` reference in values and every gradient (float32).

Agreement criterion, per tensor: every element within 1e-4 relative of the reference, or within 1e-5 of the
tensor's largest magnitude (gradients of single Gaussians are sums with cancellation, so a purely relative
test of near-zero elements would measure float32 noise, not the kernel).
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from raster_scenes import look_at_camera, random_gaussians

from sadgs.render import cpu_backend, rasterize

pytestmark = pytest.mark.skipif(not cpu_backend.available(), reason="no C++ compiler: the cpu backend falls back to torch")


def assert_agrees(actual: torch.Tensor, expected: torch.Tensor, name: str) -> None:
    scale = float(expected.detach().abs().max()) if expected.numel() else 0.0
    torch.testing.assert_close(actual.detach(), expected.detach(), rtol=1e-4, atol=1e-5 * scale + 1e-12, msg=lambda m: f"{name}: {m}")


def render_and_grads(backend, gaussians, values, viewmats, Ks, width, height, sh_degree=None, backgrounds=None, seed=0):
    inputs = {k: v.clone().requires_grad_(True) for k, v in dict(gaussians, values=values).items()}
    out = rasterize(
        inputs["means"], inputs["quats"], inputs["scales"], inputs["opacities"], inputs["values"], viewmats, Ks,
        width, height, sh_degree=sh_degree, backgrounds=backgrounds, backend=backend,
    )
    assert out.meta["backend"] == backend
    out.meta["means2d"].retain_grad()
    gen = torch.Generator().manual_seed(seed)
    loss = (out.colors * torch.randn(out.colors.shape, generator=gen)).sum()
    loss = loss + 0.1 * (out.depth * torch.randn(out.depth.shape, generator=gen)).sum()
    loss = loss + (out.alpha * torch.randn(out.alpha.shape, generator=gen)).sum()
    if loss.requires_grad:
        loss.backward()
    result = {"colors": out.colors, "depth": out.depth, "alpha": out.alpha, "radii": out.meta["radii"]}
    result["means2d.grad"] = out.meta["means2d"].grad
    result.update({f"{k}.grad": v.grad for k, v in inputs.items()})
    return result


def cameras(width, height, count):
    cams = [look_at_camera(width, height, torch.float32, offset=0.07 * i) for i in range(count)]
    return torch.stack([c[0] for c in cams]), torch.stack([c[1] for c in cams])


@pytest.mark.parametrize(
    "n, width, height, channels, n_cameras, per_camera",
    [
        (200, 37, 29, 3, 2, False),  # hard cases: behind, before near, off screen, huge, degenerate
        (400, 50, 40, 33, 1, False),  # 33 channels (34 with depth)
        (300, 33, 17, 1, 2, True),  # 1 channel, per-camera values
        (150, 16, 32, 17, 1, False),  # exactly two tiles
    ],
)
def test_cpu_matches_torch(n, width, height, channels, n_cameras, per_camera):
    gaussians = random_gaussians(n, seed=n + channels)
    gen = torch.Generator().manual_seed(n)
    shape = (n_cameras, n, channels) if per_camera else (n, channels)
    values = torch.rand(shape, generator=gen)
    backgrounds = torch.rand(n_cameras, channels, generator=gen)
    viewmats, Ks = cameras(width, height, n_cameras)
    ref = render_and_grads("torch", gaussians, values, viewmats, Ks, width, height, backgrounds=backgrounds)
    got = render_and_grads("cpu", gaussians, values, viewmats, Ks, width, height, backgrounds=backgrounds)
    assert torch.equal(ref["radii"], got["radii"])
    assert (ref["alpha"] > 0.9).any(), "scene too thin to exercise the transmittance stop"
    for key in ref:
        assert_agrees(got[key], ref[key], key)


def test_cpu_matches_torch_with_spherical_harmonics():
    n, width, height = 120, 30, 21
    gaussians = random_gaussians(n, seed=3)
    sh = 0.5 * torch.randn(n, 16, 3, generator=torch.Generator().manual_seed(3))
    viewmats, Ks = cameras(width, height, 2)
    ref = render_and_grads("torch", gaussians, sh, viewmats, Ks, width, height, sh_degree=3)
    got = render_and_grads("cpu", gaussians, sh, viewmats, Ks, width, height, sh_degree=3)
    for key in ref:
        assert_agrees(got[key], ref[key], key)


def test_cpu_dense_opaque_scene_stops_blending():
    """Many opaque layers: most pixels reach T ≤ 1e-4, and the clamped alpha = 0.999 branch is used."""
    n, width, height = 300, 24, 24
    gaussians = random_gaussians(n, seed=8, hard_cases=False)
    gaussians["opacities"] = torch.full((n,), 0.9995)
    gaussians["scales"] = gaussians["scales"] * 2
    values = torch.rand(n, 4, generator=torch.Generator().manual_seed(8))
    viewmats, Ks = cameras(width, height, 1)
    ref = render_and_grads("torch", gaussians, values, viewmats, Ks, width, height)
    got = render_and_grads("cpu", gaussians, values, viewmats, Ks, width, height)
    assert (ref["alpha"] > 0.999).float().mean() > 0.5
    for key in ref:
        assert_agrees(got[key], ref[key], key)


def test_cpu_empty_scene_and_blended_pair_count():
    viewmats, Ks = cameras(19, 9, 2)
    empty = {"means": torch.zeros(0, 3), "quats": torch.zeros(0, 4), "scales": torch.zeros(0, 3), "opacities": torch.zeros(0)}
    bg = torch.tensor([[0.3, 0.1], [0.0, 1.0]])
    out = render_and_grads("cpu", empty, torch.zeros(0, 2), viewmats, Ks, 19, 9, backgrounds=bg)
    assert out["colors"].shape == (2, 9, 19, 2) and (out["alpha"] == 0).all()
    torch.testing.assert_close(out["colors"], bg[:, None, None, :].expand(2, 9, 19, 2))

    from sadgs.render.projection import project

    g = random_gaussians(50, seed=1)
    viewmats, Ks = cameras(20, 20, 1)
    proj = project(g["means"], g["quats"], g["scales"], g["opacities"], viewmats, Ks, 20, 20)
    pairs = cpu_backend.blended_pairs(proj.means2d, proj.conics, g["opacities"][None], proj.radii, proj.depths, 20, 20)
    counted = rasterize(g["means"], g["quats"], g["scales"], g["opacities"], torch.ones(50, 1), viewmats, Ks, 20, 20, backend="cpu")
    assert 0 < pairs <= 20 * 20 * 50
    # Each blended fragment contributes weight > 0, so the count is at least the number of lit pixels.
    assert pairs >= int((counted.alpha > 0).sum())


def test_missing_compiler_falls_back_to_torch_with_a_warning(tmp_path: Path):
    script = (
        "import warnings, torch\n"
        "warnings.simplefilter('always')\n"
        "from sadgs.render import rasterize\n"
        "with warnings.catch_warnings(record=True) as caught:\n"
        "    out = rasterize(torch.zeros(1, 3) + torch.tensor([0, 0, 2.0]), torch.tensor([[1.0, 0, 0, 0]]),\n"
        "                    torch.full((1, 3), 0.1), torch.tensor([0.5]), torch.ones(1, 1), torch.eye(4)[None],\n"
        "                    torch.tensor([[[20.0, 0, 8], [0, 20.0, 8], [0, 0, 1]]]), 16, 16, backend='cpu')\n"
        "print(out.meta['backend'], any('could not be built' in str(w.message) for w in caught))\n"
    )
    env = dict(os.environ, SADGS_CACHE=str(tmp_path), CXX=str(tmp_path / "no-such-compiler"))
    env["PYTHONPATH"] = str(Path(__file__).resolve().parents[2] / "src") + os.pathsep + env.get("PYTHONPATH", "")
    done = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == ["torch", "True"]
    assert "compiling the native CPU rasterizer" in done.stderr


def test_host_tuned_build_falls_back_to_portable_flags():
    from sadgs.render import cpu_backend

    tried = []

    def build(cflags):
        tried.append(cflags)
        if "-march=native" in cflags:
            raise RuntimeError("error: unsupported option '-march=native'")
        return "portable module"

    assert cpu_backend.build_with_fallback(build) == "portable module"
    assert tried == [cpu_backend.HOST_CFLAGS, cpu_backend.PORTABLE_CFLAGS]


def test_builds_are_cached_per_cpu_per_torch_install_and_per_checkout():
    from sadgs.render import cpu_backend

    host, portable_flags = cpu_backend.HOST_CFLAGS, cpu_backend.PORTABLE_CFLAGS
    here, portable = cpu_backend.build_directory(host), cpu_backend.build_directory(portable_flags)
    assert here == cpu_backend.build_directory(host, host=cpu_backend.host_signature(), torch_dir=cpu_backend.torch_install(),
                                               source_dir=cpu_backend.source_directory())
    assert cpu_backend.build_directory(host, host="another cpu") != here
    assert cpu_backend.build_directory(portable_flags, host="another cpu") == portable  # portable: any CPU
    assert cpu_backend.build_directory(portable_flags, torch_dir="/another/venv/site-packages/torch") != portable
    for flags, built in ((portable_flags, portable), (host, here)):
        assert cpu_backend.build_directory(flags, source_dir="/another/checkout/src/sadgs/render/csrc") != built
