import re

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


def _write_vertices(path, columns: dict, text: bool = False, byte_order: str = "<", extra_elements=()) -> None:
    """A PLY whose vertex element has exactly `columns` (name → 1-D array, its dtype kept), via plyfile."""
    first = next(iter(columns.values()))
    vertex = np.empty(len(first), dtype=[(name, values.dtype.str) for name, values in columns.items()])
    for name, values in columns.items():
        vertex[name] = values
    PlyData([PlyElement.describe(vertex, "vertex"), *extra_elements], text=text, byte_order=byte_order).write(str(path))


def _columns(g: Gaussians) -> dict:
    n = len(g)
    rest = g.shN.permute(0, 2, 1).reshape(n, -1).numpy()
    out = {k: g.means[:, i].numpy() for i, k in enumerate("xyz")}
    out.update({f"f_dc_{i}": g.sh0[:, 0, i].numpy() for i in range(3)})
    out.update({f"f_rest_{i}": rest[:, i] for i in range(rest.shape[1])})
    out["opacity"] = g.logit_opacities.numpy()
    out.update({f"scale_{i}": g.log_scales[:, i].numpy() for i in range(3)})
    out.update({f"rot_{i}": g.quats[:, i].numpy() for i in range(4)})
    return out


@pytest.mark.parametrize("degree", [0, 1, 2, 3])
def test_every_sh_degree_up_to_three_loads(tmp_path, degree):
    g = random_gaussians(n=6, degree=degree)
    _write_vertices(tmp_path / "g.ply", _columns(g))
    loaded = load_ply(tmp_path / "g.ply")
    assert loaded.sh_degree == degree
    assert_same(g, loaded)


def test_other_property_types_ascii_and_big_endian_load(tmp_path):
    """float64, integer types, ASCII and big-endian bodies: converted to float32 on load."""
    g = random_gaussians(n=4, degree=1)
    columns = {k: v.astype(np.float64) for k, v in _columns(g).items()}
    columns["opacity"] = np.array([3, -2, 0, 7], dtype=np.int16)
    columns["rot_0"] = np.array([1, 2, 3, 4], dtype=np.uint8)
    for name, kwargs in [("double.ply", {}), ("ascii.ply", {"text": True}), ("big.ply", {"byte_order": ">"})]:
        _write_vertices(tmp_path / name, columns, **kwargs)
        loaded = load_ply(tmp_path / name)
        torch.testing.assert_close(loaded.means, g.means)
        assert loaded.logit_opacities.tolist() == [3.0, -2.0, 0.0, 7.0]
        assert loaded.quats[:, 0].tolist() == [1.0, 2.0, 3.0, 4.0]


def _damaged(tmp_path, case: str):
    """Write one kind of damaged PLY; return its path and the message the loader must give."""
    path = tmp_path / f"{case}.ply"
    save_ply(path, random_gaussians(n=50))
    data = path.read_bytes()
    header_end = data.index(b"end_header\n") + len(b"end_header\n")
    if case == "truncated_body":
        path.write_bytes(data[:-1])
        return path, "not a readable PLY file \\(element 'vertex': row 49: early end-of-file\\)"
    if case == "body_missing":
        path.write_bytes(data[:header_end])
        return path, "not a readable PLY file \\(element 'vertex': row 0: early end-of-file\\)"
    if case == "truncated_header":
        path.write_bytes(data[: header_end - 30])
        return path, "not a readable PLY file \\(line \\d+: early end-of-file\\)"
    if case == "wrong_magic":
        path.write_bytes(b"plx" + data[3:])
        return path, "not a readable PLY file \\(line 1: expected 'ply'\\)"
    if case == "unknown_format":
        path.write_bytes(data.replace(b"binary_little_endian", b"binary_middle_endian"))
        return path, "not a readable PLY file \\(line 2: don't understand format"
    if case == "bad_count":
        path.write_bytes(data.replace(b"element vertex 50", b"element vertex 5O"))
        return path, "not a readable PLY file \\(line 3: expected integer count\\)"
    if case == "empty_file":
        path.write_bytes(b"")
        return path, "not a readable PLY file"
    g = random_gaussians(n=5)
    if case in ("nan", "inf"):
        columns = _columns(g)
        columns["opacity"][3] = np.nan if case == "nan" else np.inf
        columns["x"][4] = np.nan if case == "nan" else -np.inf
        _write_vertices(path, columns)
        return path, "2 of 5 Gaussians have NaN or infinite values \\(first: x of vertex 4; in x, opacity\\)"
    if case == "float64_overflow":
        columns = {k: v.astype(np.float64) for k, v in _columns(g).items()}
        columns["scale_1"][0] = 1e300
        _write_vertices(path, columns)
        return path, "1 of 5 Gaussians have NaN or infinite values \\(first: scale_1 of vertex 0"
    if case == "zero_vertices":
        _write_vertices(path, {k: v[:0] for k, v in _columns(g).items()})
        return path, "the PLY holds no Gaussians \\(0 vertices\\)"
    if case == "sh_degree_4":
        _write_vertices(path, _columns(random_gaussians(n=3, degree=4)))
        return path, "72 f_rest_\\* properties match no SH degree 0..3"
    if case == "f_rest_gap":
        columns = _columns(g)
        del columns["f_rest_7"]
        _write_vertices(path, columns)
        return path, "f_rest_\\* properties are not 0..3"
    if case == "missing_rotation":
        columns = _columns(g)
        del columns["rot_3"]
        _write_vertices(path, columns)
        return path, "not a Gaussian PLY: missing properties rot_3"
    if case == "colmap_points":
        _write_vertices(path, {**{k: np.zeros(3, np.float32) for k in ("x", "y", "z", "nx", "ny", "nz")},
                               **{k: np.zeros(3, np.uint8) for k in ("red", "green", "blue")}})
        return path, "not a Gaussian PLY: missing properties f_dc_0, .*not a point cloud or mesh"
    if case == "compressed":
        _write_vertices(path, {k: np.zeros(3, np.uint32) for k in ("packed_position", "packed_rotation", "packed_scale", "packed_color")})
        return path, "a compressed \\(SuperSplat / PlayCanvas\\) PLY"
    if case == "list_property":
        columns = _columns(g)
        vertex = np.empty(5, dtype=[(k, "<f4") for k in columns] + [("indices", "O")])
        for k, v in columns.items():
            vertex[k] = v
        vertex["indices"] = [np.arange(3, dtype=np.int32)] * 5
        PlyData([PlyElement.describe(vertex, "vertex")]).write(str(path))
        return path, "its vertex element has list properties"
    raise AssertionError(case)


@pytest.mark.parametrize("case", [
    "truncated_body", "body_missing", "truncated_header", "wrong_magic", "unknown_format", "bad_count", "empty_file",
    "nan", "inf", "float64_overflow", "zero_vertices", "sh_degree_4", "f_rest_gap", "missing_rotation",
    "colmap_points", "compressed", "list_property",
])
def test_each_damaged_ply_is_one_line_naming_the_file(tmp_path, case):
    path, message = _damaged(tmp_path, case)
    with pytest.raises(SadgsError) as info:
        load_ply(path)
    text = str(info.value)
    assert "\n" not in text and text.startswith(f"{path}: ")
    assert re.search(message, text), text


def test_zero_gaussians_save(tmp_path):
    save_ply(tmp_path / "none.ply", random_gaussians(n=0, degree=2))
    assert PlyData.read(str(tmp_path / "none.ply"))["vertex"].count == 0
