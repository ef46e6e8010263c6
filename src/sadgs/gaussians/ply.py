"""Gaussian PLY files in the standard 3DGS layout, which viewers (SuperSplat, the SIBR viewer, ...) read.

Vertex properties, all float32, binary little-endian, in this order:
`x y z nx ny nz f_dc_0..2 f_rest_0..(3·(K−1)−1) opacity scale_0..2 rot_0..3`, then `f_sem_0..d−1` for
semantic features. Values are raw (pre-activation): log-scales, logit-opacity, quaternion wxyz. `f_rest` is
channel-major (all red coefficients, then green, then blue), as 3DGS writes it. Normals are zeros.
`load_ply` reads any float or integer property types in any order and endianness, so graphdeco 3DGS
(`point_cloud/iteration_*/point_cloud.ply`), gsplat's exporter (no normals) and nerfstudio's
`ns-export gaussian-splat` all load. SH degree 0..3 (0, 9, 24 or 45 `f_rest_*`), what every 3DGS renderer
evaluates. A damaged file (truncated body, wrong header, NaN or infinite values, no vertices, missing
properties) is a one-line `SadgsError` naming the file, raised before any work starts.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from sadgs.errors import input_error
from sadgs.gaussians.model import Gaussians
from sadgs.io import atomic_path

MAX_SH_DEGREE = 3
REQUIRED = ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]


def ply_property_names(sh_degree: int, feature_dim: int = 0) -> list[str]:
    """Property names, in order, of the standard layout for an SH degree and a semantic feature size."""
    rest = 3 * ((sh_degree + 1) ** 2 - 1)
    return (
        ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
        + [f"f_rest_{i}" for i in range(rest)]
        + ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
        + [f"f_sem_{i}" for i in range(feature_dim)]
    )


def save_ply(path: Path | str, g: Gaussians) -> None:
    """Write `g` atomically in the standard 3DGS layout (plus `f_sem_*` when `g.features` is set)."""
    from plyfile import PlyData, PlyElement

    g.validate()
    n = len(g)
    feature_dim = 0 if g.features is None else int(g.features.shape[1])
    columns = [
        _numpy(g.means),
        np.zeros((n, 3), dtype=np.float32),
        _numpy(g.sh0).reshape(n, 3),
        _numpy(g.shN).transpose(0, 2, 1).reshape(n, 3 * g.shN.shape[1]),
        _numpy(g.logit_opacities).reshape(n, 1),
        _numpy(g.log_scales),
        _numpy(g.quats),
    ]
    if g.features is not None:
        columns.append(_numpy(g.features))
    values = np.concatenate(columns, axis=1)
    names = ply_property_names(g.sh_degree, feature_dim)
    vertex = np.empty(n, dtype=[(name, "<f4") for name in names])
    for i, name in enumerate(names):
        vertex[name] = values[:, i]
    with atomic_path(path) as tmp:
        PlyData([PlyElement.describe(vertex, "vertex")], text=False, byte_order="<").write(str(tmp))


def _numpy(t) -> np.ndarray:
    return t.detach().to("cpu").float().numpy()


def _indexed(names: list[str], prefix: str) -> list[int]:
    pattern = re.compile(rf"^{prefix}_(\d+)$")
    return sorted(int(m.group(1)) for m in (pattern.match(n) for n in names) if m)


def _check_finite(path: Path, data: np.ndarray, names: list[str]) -> None:
    """Refuse NaN or infinite values (also float64 ones that overflow float32): a diverged training wrote
    them, and a single one turns every render that touches it into NaN."""
    bad_rows = np.zeros(len(data), dtype=bool)
    first: dict[str, int] = {}
    with np.errstate(over="ignore"):
        for name in names:
            bad = ~np.isfinite(np.asarray(data[name], dtype=np.float32))
            if bad.any():
                first.setdefault(name, int(np.argmax(bad)))
                bad_rows |= bad
    if first:
        name, row = next(iter(first.items()))
        raise input_error(path, f"{int(bad_rows.sum())} of {len(data)} Gaussians have NaN or infinite values "
                          f"(first: {name} of vertex {row}; in {', '.join(list(first)[:6])}{', ...' if len(first) > 6 else ''})",
                          "the splat's training diverged: export it from an earlier iteration or retrain")


def load_ply(path: Path | str) -> Gaussians:
    """Read a 3DGS / gsplat Gaussian PLY (any float or int property types) into raw-parameter tensors."""
    import torch
    from plyfile import PlyData

    path = Path(path)
    if not path.is_file():
        raise input_error(path, "Gaussian PLY not found")
    try:
        ply = PlyData.read(str(path))
        vertex = ply["vertex"]
        data = vertex.data
    except KeyError:
        raise input_error(path, "PLY has no vertex element", "expected a 3DGS point_cloud.ply") from None
    except Exception as exc:  # plyfile raises PlyParseError, ValueError, EOFError on damaged files
        detail = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        detail = detail if len(detail) <= 120 else detail[:117] + "..."
        raise input_error(path, f"not a readable PLY file ({detail})",
                          "the file is damaged or incomplete: copy or export it again") from None
    names = list(data.dtype.names or ())
    missing = [n for n in REQUIRED if n not in names]
    if "packed_position" in names or "chunk" in [e.name for e in ply.elements]:
        raise input_error(path, "a compressed (SuperSplat / PlayCanvas) PLY, not the 3DGS layout",
                          "export an uncompressed PLY, e.g. with SuperSplat's 'Export > PLY'")
    if missing:
        raise input_error(path, f"not a Gaussian PLY: missing properties {', '.join(missing)}",
                          "expected a trained 3DGS splat (x y z f_dc_* opacity scale_* rot_*), not a point cloud or mesh")
    if any(data.dtype[n].kind not in "fiu" for n in names):
        raise input_error(path, "not a Gaussian PLY: its vertex element has list properties", "expected the 3DGS layout")
    n = len(data)
    if n == 0:
        raise input_error(path, "the PLY holds no Gaussians (0 vertices)", "export the trained splat again")
    rest = _indexed(names, "f_rest")
    if rest != list(range(len(rest))) or len(rest) % 3:
        raise input_error(path, f"f_rest_* properties are not 0..3·(K-1)-1 (found {len(rest)})")
    bases = len(rest) // 3 + 1
    degree = round(bases**0.5) - 1
    if (degree + 1) ** 2 != bases or degree > MAX_SH_DEGREE:
        raise input_error(path, f"{len(rest)} f_rest_* properties match no SH degree 0..{MAX_SH_DEGREE} (expected 0, 9, 24 or 45)")
    sem = _indexed(names, "f_sem")
    if sem != list(range(len(sem))):
        raise input_error(path, "f_sem_* properties are not numbered 0..d-1")
    _check_finite(path, data, REQUIRED + [f"f_rest_{i}" for i in rest] + [f"f_sem_{i}" for i in sem])

    def column(*keys: str) -> np.ndarray:
        return np.stack([np.asarray(data[k], dtype=np.float32) for k in keys], axis=1)

    sh_rest = column(*[f"f_rest_{i}" for i in rest]) if rest else np.zeros((n, 0), dtype=np.float32)
    tensors = dict(
        means=column("x", "y", "z"),
        quats=column("rot_0", "rot_1", "rot_2", "rot_3"),
        log_scales=column("scale_0", "scale_1", "scale_2"),
        logit_opacities=np.asarray(data["opacity"], dtype=np.float32),
        sh0=column("f_dc_0", "f_dc_1", "f_dc_2").reshape(n, 1, 3),
        shN=sh_rest.reshape(n, 3, bases - 1).transpose(0, 2, 1),
    )
    features = column(*[f"f_sem_{i}" for i in sem]) if sem else None
    return Gaussians(
        **{k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in tensors.items()},
        features=None if features is None else torch.from_numpy(features),
    )
