"""The Gaussians that make up a queried object: `sadgs export` and the viewer's "export selection".

A Gaussian's own feature is only constrained through the renders it contributes to, so floaters and
rarely seen Gaussians carry features that can pass any threshold. The selection therefore goes through the
2D masks instead: over the training views, each Gaussian's blending weights (α_i T_i per pixel, what it
contributes to the rendered image) are summed inside the query's mask and over the whole view. Rendering
a constant per-Gaussian value x_i = 1 and backpropagating the mask gives exactly Σ_pixels mask · α_i T_i as
∂/∂x_i, so one render and one backward pass per view give both sums; the masks of several queries are channels
of the same render, so a run's queries share one pass over the views.

The masks (`query.extract_masks`): by default the query's relevancy above `extract_level` of its range over
all training views (the LERF-OVS protocol's min-max rule on the raw relevancy, over the views together so that
a view without the object stays empty) and above the neutral 0.5; the protocols never use an absolute
threshold, and a field whose scores for an object never reach one would otherwise export nothing. The viewer
passes its slider's absolute threshold instead.

Selected: Gaussians at least `min_opacity` opaque, seen (total weight ≥ `extract_min_weight`), with at
least `extract_share` of their weight inside the masks; of those, the connected part (two Gaussians touch
when their centres are closer than `extract_neighbour_scale` × the sum of their largest standard
deviations) that holds the best match, the candidate with the most weight inside the masks.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np
import torch

from sadgs.errors import SadgsError
from sadgs.query.field import SemanticField
from sadgs.query.relevancy import FoldedQuery, segment
from sadgs.scene.types import Camera


@dataclass
class Extraction:
    selected: np.ndarray
    """(N,) bool: the object's Gaussians."""
    inside: np.ndarray
    """(N,) summed blending weight inside the query's masks over the training views."""
    seen: np.ndarray
    """(N,) summed blending weight over the whole training views."""
    candidates: int
    """Gaussians that passed the share test, before keeping the connected part."""
    best: int
    """Index of the best match (the component's seed); −1 when nothing passed."""


MAP_CACHE_BYTES = 512 << 20
"""The relevancy maps of the training views are kept (in host memory) between the range pass and the weight
pass while they fit in this; beyond it they are rendered again."""
NEUTRAL_RELEVANCY = 0.5
"""The scene-range masks never take a pixel at or below this relevancy: there the query is no more like the
pixel's feature than its best competitor is (a canonical phrase, or in the scene-aware mode an unnamed
object), so a query the scene does not hold exports nothing."""


def training_cameras(field: SemanticField) -> list[Camera]:
    """The views the extraction sums over: the training views, or all views when the scene has no split."""
    return [c for c in field.cameras if c.split == "train"] or list(field.cameras)


def relevancy_range(field: SemanticField, folded: FoldedQuery, cameras: Sequence[Camera], progress: bool = False,
                    cache_bytes: int = MAP_CACHE_BYTES) -> tuple[torch.Tensor, torch.Tensor, Optional[list[torch.Tensor]]]:
    """(lowest, highest) relevancy of each folded query over the views, (Q,) each, and the views' (Q, H, W)
    maps when they fit in `cache_bytes` (else None)."""
    from tqdm import tqdm

    keep = sum(c.width * c.height for c in cameras) * folded.n_queries * 4 <= cache_bytes
    maps: list[torch.Tensor] = []
    low = torch.full((folded.n_queries,), math.inf)
    high = torch.full((folded.n_queries,), -math.inf)
    for camera in tqdm(cameras, desc=f"relevancy range of {folded.n_queries} queries", unit="view",
                       disable=None if progress else True):
        rel = field.relevancy_maps(camera, folded)
        low = torch.minimum(low, rel.amin(dim=(1, 2)).float().cpu())
        high = torch.maximum(high, rel.amax(dim=(1, 2)).float().cpu())
        if keep:
            maps.append(rel.cpu())
    return low, high, maps if keep else None


def scene_range_cut(low: torch.Tensor, high: torch.Tensor, level: float) -> torch.Tensor:
    """The scene-range masks' relevancy cut per query: `level` of the way from its lowest to its highest relevancy
    over the training views, and never below `NEUTRAL_RELEVANCY`."""
    return (low + level * (high - low)).clamp_min(NEUTRAL_RELEVANCY)


def mask_weights(field: SemanticField, folded: FoldedQuery, threshold: Optional[float], progress: bool = False,
                 cache_bytes: int = MAP_CACHE_BYTES) -> tuple[np.ndarray, np.ndarray]:
    """(inside, seen): per Gaussian, the blending weight it puts inside each folded query's mask, (Q, N), and
    over the view, (N,), summed over the training views (all views when the scene has no split). The masks are
    relevancy > `threshold`, or with None the scene-range masks of the module docstring (`scene_range_cut`).
    One render of Q + 1 channels and one backward pass per view, whatever the number of queries."""
    from tqdm import tqdm

    from sadgs.render import render_gaussians

    cameras = training_cameras(field)
    gaussians = field.gaussians
    n, queries = len(gaussians), folded.n_queries
    if threshold is None:
        low, high, maps = relevancy_range(field, folded, cameras, progress, cache_bytes)
        cut = scene_range_cut(low, high, field.cfg.query.extract_level).to(field.device)[:, None, None]
    inside = torch.zeros(queries, n, dtype=torch.float64)
    seen = torch.zeros(n, dtype=torch.float64)
    # disable=None: tqdm's rule, a bar on a terminal only (an export's one-line error stays one line in a log)
    for index, camera in enumerate(tqdm(cameras, desc=f"3D extraction of {folded.n_queries} queries", unit="view",
                                        disable=None if progress else True)):
        if threshold is None:
            rel = maps[index].to(field.device) if maps is not None else field.relevancy_maps(camera, folded)
            masks = rel > cut  # equal lowest and highest: nothing passes
        else:
            masks = segment(field.relevancy_maps(camera, folded), threshold)
        masks = masks.to(gaussians.means.dtype)  # (Q, H, W)
        ones = torch.ones(n, queries + 1, dtype=gaussians.means.dtype, device=gaussians.means.device, requires_grad=True)
        probe = dataclasses.replace(gaussians, features=ones)
        with torch.enable_grad():
            image = render_gaussians(probe, [camera], channels="features", backend=field.runtime.backend,
                                     background=0.0).colors[0]  # (H, W, Q + 1)
            ((image[..., :queries] * masks.permute(1, 2, 0)).sum() + image[..., queries].sum()).backward()
        grad = ones.grad.detach().double().cpu()
        inside += grad[:, :queries].T
        seen += grad[:, queries]
    return inside.numpy(), seen.numpy()


def mask_rule(field: SemanticField, threshold: Optional[float] = None) -> str:
    """How `extract_objects(field, ..., threshold)` makes its masks, for messages and query.json."""
    if threshold is None and field.cfg.query.extract_masks == "scene":
        return (f"relevancy above {field.cfg.query.extract_level:g} of its range over the training views "
                f"and above {NEUTRAL_RELEVANCY:g}")
    return f"relevancy > {field.threshold if threshold is None else threshold:.3f}"


def connected_part(points: np.ndarray, sigmas: np.ndarray, seed: int, scale: float) -> np.ndarray:
    """(len(points),) bool: the points linked to `seed` through pairs whose centres are closer than `scale` ×
    the sum of their largest standard deviations (σ above the 95th percentile counts as that percentile, so
    that a few huge Gaussians do not link everything)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    if len(points) < 2:
        return np.ones(len(points), dtype=bool)
    sigmas = np.minimum(sigmas, np.percentile(sigmas, 95))
    tree = cKDTree(points)
    pairs = tree.query_pairs(2.0 * scale * float(sigmas.max()), output_type="ndarray")
    if len(pairs):
        distance = np.linalg.norm(points[pairs[:, 0]] - points[pairs[:, 1]], axis=1)
        pairs = pairs[distance < scale * (sigmas[pairs[:, 0]] + sigmas[pairs[:, 1]])]
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(points), len(points)))
    _, labels = connected_components(graph, directed=False)
    return labels == labels[seed]


def check_extract_options(field: SemanticField) -> None:
    cfg = field.cfg.query
    if not 0.0 < cfg.extract_share <= 1.0 or cfg.extract_min_weight < 0 or cfg.extract_neighbour_scale <= 0:
        raise SadgsError(f"--query.extract-share {cfg.extract_share} must be in (0, 1], --query.extract-min-weight "
                         f"{cfg.extract_min_weight} >= 0 and --query.extract-neighbour-scale {cfg.extract_neighbour_scale} > 0")
    if cfg.extract_masks not in ("scene", "threshold"):
        raise SadgsError(f"--query.extract-masks {cfg.extract_masks!r}: one of scene, threshold")
    if not 0.0 <= cfg.extract_level < 1.0:
        raise SadgsError(f"--query.extract-level {cfg.extract_level}: must be in [0, 1) (the LERF-OVS rule is 0.7)")


def select_object(field: SemanticField, inside: np.ndarray, seen: np.ndarray) -> Extraction:
    """The selection of the module docstring from `mask_weights`' sums, with the field's extraction options."""
    check_extract_options(field)
    cfg = field.cfg.query
    opaque = (field.gaussians.opacities >= cfg.min_opacity).cpu().numpy()
    share = inside / np.maximum(seen, 1e-12)
    passed = opaque & (seen >= max(cfg.extract_min_weight, 1e-12)) & (share >= cfg.extract_share)
    selected = np.zeros(len(share), dtype=bool)
    if not passed.any():
        return Extraction(selected, inside, seen, 0, -1)
    index = np.flatnonzero(passed)
    best_local = int(np.argmax(inside[index]))
    sigmas = field.gaussians.log_scales.detach().exp().max(dim=1).values.cpu().numpy()
    part = connected_part(field.means()[index], sigmas[index], best_local, cfg.extract_neighbour_scale)
    selected[index[part]] = True
    return Extraction(selected, inside, seen, int(passed.sum()), int(index[best_local]))


def extract_objects(field: SemanticField, folded: FoldedQuery, threshold: Optional[float] = None,
                    progress: bool = False) -> list[Extraction]:
    """Each folded query's object (see the module docstring), with the masks of `query.extract_masks`, or
    r > `threshold` when one is given (the viewer's slider), from one pass over the training views (two with
    the scene-range masks when their maps do not fit in memory)."""
    check_extract_options(field)  # before the renders
    if threshold is None and field.cfg.query.extract_masks == "threshold":
        threshold = field.threshold
    inside, seen = mask_weights(field, folded, threshold, progress)
    return [select_object(field, row, seen) for row in inside]
