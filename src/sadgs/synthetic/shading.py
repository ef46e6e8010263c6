"""Procedural textures and shading: the colour of each ray-cast hit (numpy only).

`albedo` evaluates a part's texture (solid, faces, stripes, wood, value noise, the sticker cube) at surface
points in the part's local frame, and `shade` lights each ray's hit with Lambert + ambient under the spec's
light, the sky gradient where the ray escapes. They are apart from `geometry.py`, which answers only where a
ray lands and on which primitive: the ids, depth and sparse points never need a colour, and a new texture
touches this file alone.
"""

from __future__ import annotations

import numpy as np

from sadgs.synthetic.geometry import Hits, Primitive, matmul
from sadgs.synthetic.spec import SceneSpec, TextureSpec


def _hash_noise(cells: np.ndarray) -> np.ndarray:
    """Deterministic pseudo-random value in [0, 1) per integer lattice point."""
    x = np.sin(np.einsum("ij,j->i", cells, np.array([127.1, 311.7, 74.7]))) * 43758.5453
    return x - np.floor(x)


def value_noise(p: np.ndarray, scale: float) -> np.ndarray:
    """Smooth (trilinear, smoothstep-weighted) lattice noise in [0, 1] with feature size `scale`."""
    q = p / scale
    base = np.floor(q)
    f = q - base
    w = f * f * (3 - 2 * f)
    total = np.zeros(len(p))
    for corner in np.ndindex(2, 2, 2):
        c = np.asarray(corner, dtype=np.float64)
        weight = np.prod(np.where(c == 1, w, 1 - w), axis=1)
        total += weight * _hash_noise(base + c)
    return total


def albedo(prim: Primitive, p_local: np.ndarray, n_local: np.ndarray) -> np.ndarray:
    """Procedural colour (N×3 in [0, 1]) of the surface points of one primitive."""
    tex: TextureSpec = prim.part.texture
    color = np.asarray(tex.color, dtype=np.float64)
    n = len(p_local)
    if tex.kind == "solid":
        out = np.tile(color, (n, 1))
    elif tex.kind == "faces":
        out = np.tile(color, (n, 1))
        if tex.top is not None:
            out[n_local[:, 2] > 0.5] = tex.top
        if tex.bottom is not None:
            out[n_local[:, 2] < -0.5] = tex.bottom
    elif tex.kind == "stripes":
        band = np.floor(p_local[:, tex.axis] / tex.period).astype(np.int64) % 2 == 1
        out = np.where(band[:, None], np.asarray(tex.color2), color)
    elif tex.kind == "wood":
        x, y = p_local[:, 0] / tex.period, p_local[:, 1] / tex.period
        wobble = 0.12 * np.sin(2 * np.pi * y / 9.0) + 0.07 * np.sin(2 * np.pi * (0.6 * y + 0.3 * x) / 3.7)
        ring = (0.5 + 0.5 * np.sin(2 * np.pi * (x + wobble))) ** 2
        grain = 1.0 + tex.amount * np.sin(2 * np.pi * (7.3 * x + 0.4 * np.sin(1.7 * y))) * np.sin(2 * np.pi * 0.9 * y + x)
        out = (color + (np.asarray(tex.color2) - color) * ring[:, None]) * grain[:, None]
    elif tex.kind == "noise":
        out = color * (1.0 + 2.0 * tex.amount * (value_noise(p_local, tex.period) - 0.5))[:, None]
    else:  # cube: 3×3 stickers per face, dark gaps between them
        half = prim.half_extent()
        axis = np.abs(n_local).argmax(axis=1)
        face = 2 * axis + (np.take_along_axis(n_local, axis[:, None], 1)[:, 0] < 0)
        out = np.asarray(tex.colors, dtype=np.float64)[face]
        uv = (p_local / half + 1.0) * 1.5  # 0..3 across each face
        frac = uv - np.floor(uv)
        edge = np.minimum(frac, 1 - frac) < 0.08
        edge[np.arange(n), axis] = False
        out[edge.any(axis=1)] = 0.06
    return np.clip(out, 0.0, 1.0)


def shade(spec: SceneSpec, primitives: list[Primitive], hits: Hits, origins: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """Lambert + ambient colour of each ray's hit (sky gradient where the ray escapes)."""
    light = spec.light
    to_light = np.asarray(light.direction, dtype=np.float64)
    to_light /= np.linalg.norm(to_light)
    rgb = np.empty_like(dirs)
    sky = hits.primitive < 0
    up = np.clip(dirs[sky, 2], 0.0, 1.0)[:, None]
    rgb[sky] = np.asarray(light.sky_bottom) + (np.asarray(light.sky_top) - np.asarray(light.sky_bottom)) * up
    origins = np.broadcast_to(origins, dirs.shape)
    order = np.argsort(hits.primitive, kind="stable")
    bounds = np.searchsorted(hits.primitive[order], np.arange(-1, len(primitives) + 1))
    for index, prim in enumerate(primitives):
        sel = order[bounds[index + 1] : bounds[index + 2]]
        if sel.size == 0:
            continue
        p_world = origins[sel] + hits.t[sel, None] * dirs[sel]
        p_local = prim.to_local(p_world)
        n_local = prim.normal_local(p_local)
        d_local = matmul(dirs[sel], prim.R)
        facing = np.where(np.einsum("ij,ij->i", n_local, d_local) > 0, -1.0, 1.0)
        n_world = matmul(n_local * facing[:, None], prim.R.T)
        lambert = np.clip(np.einsum("ij,j->i", n_world, to_light), 0.0, 1.0)
        rgb[sel] = albedo(prim, p_local, n_local) * (light.ambient + light.diffuse * lambert)[:, None]
    return np.clip(rgb, 0.0, 1.0)
