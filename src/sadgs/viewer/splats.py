"""The run's Gaussians as viser splats, recoloured by a query, and picked by a click ray.

viser draws view-independent colours, so a splat's colour is its SH DC term (what a 3DGS viewer shows from
far away). Recolouring never moves or reshapes a splat: only colour and opacity change, so a query is one
colour buffer sent to the browser, not the whole scene.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Optional

import numpy as np

from sadgs.gaussians.model import SH_C0, Gaussians

ColourMode = Literal["matches", "relevancy"]
COLOUR_MODES: tuple[ColourMode, ...] = ("matches", "relevancy")
"""`matches`: Gaussians above the threshold tinted, the rest faded; `relevancy`: every Gaussian coloured by its
relevancy (turbo, min-max over the visible Gaussians, as the protocols normalise maps)."""
HIGHLIGHT = np.array([1.0, 0.1, 0.85], dtype=np.float32)
"""Magenta: no object of a tabletop or a room is this colour, so a match stands out on any of them."""
HIGHLIGHT_MIX = 0.7
"""Share of the highlight in a match's colour; the rest keeps the object's own shading visible."""
DIM_OPACITY = 0.15
"""Opacity factor of the Gaussians that do not match: faded, not removed, so the context stays."""
PICK_SIGMAS = 2.0
"""A click ray hits a Gaussian when it passes within this many of its largest standard deviations."""


@dataclass
class SplatArrays:
    """What viser's `add_gaussian_splats` takes, plus what picking needs; all float32 numpy on the CPU."""

    centers: np.ndarray
    """(N, 3) means."""
    covariances: np.ndarray
    """(N, 3, 3) world covariances R S Sᵀ Rᵀ."""
    rgbs: np.ndarray
    """(N, 3) colour in [0, 1] (SH DC)."""
    opacities: np.ndarray
    """(N, 1) activated opacity."""
    radii: np.ndarray
    """(N,) largest standard deviation."""

    def __len__(self) -> int:
        return int(self.centers.shape[0])


def splat_arrays(g: Gaussians) -> SplatArrays:
    """Activate a `Gaussians` into viser's splat arrays."""
    import torch

    from sadgs.render.projection import covariances

    with torch.no_grad():
        cov = covariances(g.quats.float(), g.scales.float())
        rgb = (SH_C0 * g.sh0[:, 0, :].float() + 0.5).clamp(0.0, 1.0)
        return SplatArrays(
            centers=g.means.detach().float().cpu().numpy(),
            covariances=cov.cpu().numpy().astype(np.float32),
            rgbs=rgb.cpu().numpy(),
            opacities=g.opacities.detach().float().cpu().numpy()[:, None],
            radii=g.scales.detach().float().max(dim=-1).values.cpu().numpy(),
        )


def normalised(relevancy: np.ndarray, visible: np.ndarray) -> np.ndarray:
    """Relevancy min-max scaled to [0, 1] over the visible Gaussians (a flat field maps to 0)."""
    shown = relevancy[visible] if visible.any() else relevancy
    lo, hi = float(shown.min()), float(shown.max())
    return np.clip((relevancy - lo) / max(hi - lo, 1e-9), 0.0, 1.0).astype(np.float32)


def recolour(splats: SplatArrays, relevancy: Optional[np.ndarray], threshold: float, mode: ColourMode,
             visible: Optional[np.ndarray] = None) -> tuple[np.ndarray, np.ndarray]:
    """(rgbs (N, 3), opacities (N, 1)) that show a query's relevancy (N,); without one, the scene's own colours.

    `matches`: the Gaussians above `threshold` change colour, the others keep theirs and fade. `relevancy`:
    every colour is the turbo colour of the normalised relevancy, opacities unchanged. `visible`: the
    Gaussians that count for the normalisation (default: all)."""
    from sadgs.query.relevancy import segment
    from sadgs.query.stage import heatmap

    if relevancy is None:
        return splats.rgbs, splats.opacities
    if relevancy.shape != (len(splats),):
        raise ValueError(f"relevancy has shape {relevancy.shape}, expected ({len(splats)},)")
    if mode == "relevancy":
        shown = np.ones(len(splats), bool) if visible is None else visible
        return heatmap(normalised(relevancy, shown)).astype(np.float32) / 255.0, splats.opacities
    if mode != "matches":
        raise ValueError(f"colour mode {mode!r}: choose one of {', '.join(COLOUR_MODES)}")
    selected = segment(relevancy, threshold)
    rgbs = splats.rgbs.copy()
    rgbs[selected] = (1.0 - HIGHLIGHT_MIX) * rgbs[selected] + HIGHLIGHT_MIX * HIGHLIGHT
    opacities = splats.opacities.copy()
    opacities[~selected] *= DIM_OPACITY
    return rgbs, opacities


def pick(splats: SplatArrays, origin: np.ndarray, direction: np.ndarray, eligible: Optional[np.ndarray] = None) -> Optional[int]:
    """Index of the first Gaussian along a click ray (within PICK_SIGMAS of its largest σ), or None.

    `eligible` masks out Gaussians that cannot be seen (too transparent)."""
    direction = np.asarray(direction, np.float64)
    direction = direction / max(float(np.linalg.norm(direction)), 1e-12)
    offset = splats.centers.astype(np.float64) - np.asarray(origin, np.float64)
    along = offset @ direction
    across = np.linalg.norm(offset - along[:, None] * direction, axis=1)
    hit = (along > 0) & (across <= PICK_SIGMAS * splats.radii)
    if eligible is not None:
        hit &= eligible
    if not hit.any():
        return None
    candidates = np.flatnonzero(hit)
    return int(candidates[np.argmin(along[candidates])])


def to_uint8(values: np.ndarray) -> np.ndarray:
    """[0, 1] floats to uint8, rounded: the one conversion for the first upload and every recolouring, so an
    unchanged colour is the same byte in both."""
    return np.clip(np.rint(values * 255.0), 0, 255).astype(np.uint8)


def rgba_words(rgbs: np.ndarray, opacities: np.ndarray) -> np.ndarray:
    """(N,) uint32 RGBA words in viser's splat buffer layout (column 7: four uint8, R first)."""
    rgba = np.empty((rgbs.shape[0], 4), np.uint8)
    rgba[:, :3] = to_uint8(rgbs)
    rgba[:, 3] = to_uint8(opacities[:, 0])
    return rgba.view(np.uint32)[:, 0]
