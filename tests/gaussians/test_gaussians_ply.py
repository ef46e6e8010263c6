import numpy as np
import pytest
import torch
from plyfile import PlyData, PlyElement

from sadgs.errors import SadgsError
from sadgs.gaussians.model import Gaussians
from sadgs.gaussians.ply import load_ply, ply_property_names, save_ply


def random_gaussians(n: int = 7, degree: int = 3, feature_dim: int | None = None, seed: int = 0) -> Gaussians:
    g = torch.Generator().manual_seed(seed)
    rest = (degree + 1) ** 2 - 1
    return Gaussians(
        means=torch.randn(n, 3, generator=g),
        quats=torch.randn(n, 4, generator=g),
        log_scales=torch.randn(n, 3, generator=g),
        logit_opacities=torch.randn(n, generator=g),
        sh0=torch.randn(n, 1, 3, generator=g),
        shN=torch.randn(n, rest, 3, generator=g),
        features=None if feature_dim is None else torch.randn(n, feature_dim, generator=g),
    )


def assert_same(a: Gaussians, b: Gaussians) -> None:
    for name in ("means", "quats", "log_scales", "logit_opacities", "sh0", "shN"):
        torch.testing.assert_close(getattr(a, name), getattr(b, name), rtol=0, atol=0)
    assert (a.features is None) == (b.features is None)
    if a.features is not None:
        torch.testing.assert_close(a.features, b.features, rtol=0, atol=0)


def test_round_trip_and_exact_standard_layout(tmp_path):
    g = random_gaussians()
    path = tmp_path / "point_cloud.ply"
    save_ply(path, g)
    assert_same(g, load_ply(path))
    ply = PlyData.read(str(path))
    assert ply.header.splitlines()[1] == "format binary_little_endian 1.0"
    names = [p.name for p in ply["vertex"].properties]
    expected = ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"] + [f"f_rest_{i}" for i in range(45)]
    expected += ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    assert names == expected == ply_property_names(3)
    assert all(p.val_dtype in ("f4", "float32", "float") for p in ply["vertex"].properties)
    # channel-major f_rest: f_rest_{c·15 + k} is coefficient k+1 of colour channel c
    vertex = ply["vertex"]
    assert vertex["f_rest_16"][2] == pytest.approx(float(g.shN[2, 1, 1]))
    assert vertex["f_rest_30"][4] == pytest.approx(float(g.shN[4, 0, 2]))
    assert not list(tmp_path.glob(".*tmp*"))


def test_semantic_features_round_trip_after_the_standard_properties(tmp_path):
    g = random_gaussians(degree=1, feature_dim=16)
    path = tmp_path / "semantic.ply"
    save_ply(path, g)
    names = [p.name for p in PlyData.read(str(path))["vertex"].properties]
    assert names[: len(ply_property_names(1))] == ply_property_names(1)
    assert names[len(ply_property_names(1)) :] == [f"f_sem_{i}" for i in range(16)]
    loaded = load_ply(path)
    assert loaded.sh_degree == 1 and loaded.features.shape == (7, 16)
    assert_same(g, loaded)


def test_degree_zero_round_trip(tmp_path):
    g = random_gaussians(degree=0)
    save_ply(tmp_path / "g.ply", g)
    loaded = load_ply(tmp_path / "g.ply")
    assert loaded.shN.shape == (7, 0, 3) and loaded.sh_degree == 0
    assert_same(g, loaded)


def test_reads_gsplat_exporter_layout_without_normals(tmp_path):
    """gsplat's export_splats(format="ply"): x y z f_dc f_rest(channel-major) opacity scale rot, no nx ny nz."""
    g = random_gaussians(n=5, degree=2)
    rest = g.shN.permute(0, 2, 1).reshape(5, -1).numpy()
    columns = [g.means.numpy(), g.sh0.reshape(5, 3).numpy(), rest, g.logit_opacities[:, None].numpy(), g.log_scales.numpy(), g.quats.numpy()]
    names = ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2"] + [f"f_rest_{i}" for i in range(rest.shape[1])]
    names += ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    values = np.concatenate(columns, axis=1)
    vertex = np.empty(5, dtype=[(n, "<f4") for n in names])
    for i, n in enumerate(names):
        vertex[n] = values[:, i]
    PlyData([PlyElement.describe(vertex, "vertex")], byte_order="<").write(str(tmp_path / "gsplat.ply"))
    loaded = load_ply(tmp_path / "gsplat.ply")
    assert loaded.sh_degree == 2
    assert_same(g, loaded)


def test_bad_ply_files_are_one_line_errors(tmp_path):
    with pytest.raises(SadgsError, match="missing.ply: Gaussian PLY not found"):
        load_ply(tmp_path / "missing.ply")
    (tmp_path / "garbage.ply").write_bytes(b"not a ply at all")
    with pytest.raises(SadgsError, match="garbage.ply: not a readable PLY file") as info:
        load_ply(tmp_path / "garbage.ply")
    assert "\n" not in str(info.value)
    save_ply(tmp_path / "cut.ply", random_gaussians(n=100))
    data = (tmp_path / "cut.ply").read_bytes()
    (tmp_path / "cut.ply").write_bytes(data[: len(data) - 1000])
    with pytest.raises(SadgsError, match="cut.ply: not a readable PLY file"):
        load_ply(tmp_path / "cut.ply")
    points = np.zeros(3, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4")])
    PlyData([PlyElement.describe(points, "vertex")]).write(str(tmp_path / "points.ply"))
    with pytest.raises(SadgsError, match="points.ply: not a Gaussian PLY: missing properties f_dc_0"):
        load_ply(tmp_path / "points.ply")


def test_failed_write_leaves_no_file(tmp_path):
    g = random_gaussians()
    g.means = g.means[:3]  # inconsistent shapes: validate() refuses before anything is written
    with pytest.raises(ValueError):
        save_ply(tmp_path / "bad.ply", g)
    assert list(tmp_path.iterdir()) == []
