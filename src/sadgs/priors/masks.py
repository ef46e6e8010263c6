"""Automatic masks per image, deduplicated and painted into one id map (the SAM and SAM2 models that make the
candidates: `sam_models`), and the `--priors.masks` spec.

A generator returns overlapping candidate masks with scores. `masks_to_id_map` turns them into one
H×W id map without per-pixel Python loops:
  1. drop speckles and whole-frame masks by area;
  2. compute all pairwise overlaps at once on a box-averaged grid (`mask_grid`, one matrix product);
  3. greedy NMS in score order on those matrices: duplicates (IoU) and parts of a kept mask
     (containment) are suppressed;
  4. paint the survivors larger first, smaller on top, so that small objects lying on large ones
     (a cup on a table) keep their pixels.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np

from sadgs.config import PriorsConfig
from sadgs.errors import SadgsError

SAM2_CHECKPOINTS_URL = "https://github.com/facebookresearch/sam2#download-checkpoints"
SAM_CHECKPOINTS_URL = "https://github.com/facebookresearch/segment-anything#model-checkpoints"


# ---- overlaps and NMS ------------------------------------------------------------------------------


def grid_cell(shape: tuple[int, int], resolution: int) -> int:
    """Side in pixels of the square grid cells that give `resolution` cells along the longer side."""
    return max(1, math.ceil(max(shape) / max(1, resolution)))


def mask_grid(masks: np.ndarray, resolution: int) -> np.ndarray:
    """(N, H, W) bool → (N, cells) float32 coverage fractions on a grid with `resolution` cells along the
    longer side (box sums with torch's pooling, in chunks so memory stays at a few full-size masks).
    Border cells that overhang the image count their outside pixels as empty."""
    import torch
    import torch.nn.functional as F

    masks = np.asarray(masks, dtype=bool)
    n, h, w = masks.shape
    f = grid_cell((h, w), resolution)
    gh, gw = math.ceil(h / f), math.ceil(w / f)
    out = np.empty((n, gh * gw), dtype=np.float32)
    chunk = max(1, (1 << 24) // max(1, h * w))
    for start in range(0, n, chunk):
        block = torch.from_numpy(masks[start : start + chunk]).to(torch.float32)[:, None]
        sums = F.avg_pool2d(block, f, stride=f, ceil_mode=True, divisor_override=1)
        out[start : start + chunk] = (sums / (f * f)).reshape(len(block), -1).numpy()
    return out


def grid_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU matrix (len(a), len(b)) between two sets of grids. Self-products stand in for the areas, so a
    mask has IoU exactly 1 with itself even where grid cells are partly covered."""
    inter = a @ b.T
    area_a = np.einsum("ij,ij->i", a, a)[:, None]
    area_b = np.einsum("ij,ij->i", b, b)[None, :]
    union = area_a + area_b - inter
    return np.where(union > 0, inter / np.maximum(union, 1e-12), 0.0)


def nms_masks(masks: np.ndarray, scores: np.ndarray, cfg: PriorsConfig) -> np.ndarray:
    """Indices of the masks kept by greedy IoU + containment NMS in descending score order."""
    return nms_grids(mask_grid(masks, cfg.nms_resolution), scores, cfg)


def nms_grids(grid: np.ndarray, scores: np.ndarray, cfg: PriorsConfig) -> np.ndarray:
    """`nms_masks` on precomputed grids: all overlaps from one matrix product, then a greedy pass over
    the masks (one vector operation per mask, none per pixel)."""
    n = len(grid)
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    inter = grid @ grid.T
    self_area = np.diag(inter).copy()
    union = self_area[:, None] + self_area[None, :] - inter
    iou = np.where(union > 0, inter / np.maximum(union, 1e-12), 0.0)
    inside = inter / np.maximum(self_area[:, None], 1e-12)  # inside[j, i]: fraction of j lying in i
    suppressed = np.zeros(n, dtype=bool)
    keep = []
    for i in np.argsort(-np.asarray(scores), kind="stable"):
        if suppressed[i]:
            continue
        keep.append(i)
        suppressed |= (iou[i] > cfg.nms_iou) | (inside[:, i] > cfg.nms_containment)
    return np.asarray(keep, dtype=np.int64)


def paint_id_map(masks: np.ndarray, min_pixels: int = 1) -> np.ndarray:
    """Paint masks into an int32 id map, larger first so smaller ones stay on top; ids 1..K by decreasing
    area, and masks left with fewer than `min_pixels` visible pixels are dropped."""
    masks = np.asarray(masks, dtype=bool)
    if masks.ndim != 3:
        raise ValueError(f"masks must be (N, H, W), got {masks.shape}")
    n, h, w = masks.shape
    areas = masks.reshape(n, -1).sum(axis=1)
    order = np.argsort(-areas, kind="stable")
    while True:
        # a mask hidden under smaller ones is dropped and the pass repeated, so what lay beneath shows again
        id_map = np.zeros((h, w), dtype=np.int32)
        for rank, index in enumerate(order, start=1):
            id_map[masks[index]] = rank
        visible = np.bincount(id_map.ravel(), minlength=len(order) + 1)[1:]
        if (visible >= max(1, min_pixels)).all():
            return id_map
        order = order[visible >= max(1, min_pixels)]


def masks_to_id_map(masks: np.ndarray, scores: np.ndarray, cfg: PriorsConfig) -> np.ndarray:
    """Candidate masks (N, H, W) with scores → one deduplicated id map (int32, 0 = background)."""
    masks = np.asarray(masks, dtype=bool)
    if masks.ndim != 3:
        raise ValueError(f"masks must be (N, H, W), got {masks.shape}")
    n, h, w = masks.shape
    if n == 0:
        return np.zeros((h, w), dtype=np.int32)
    min_pixels = max(1, int(round(cfg.min_mask_fraction * h * w)))
    grid = mask_grid(masks, cfg.nms_resolution)
    areas = grid.sum(axis=1, dtype=np.float64) * grid_cell((h, w), cfg.nms_resolution) ** 2  # exact pixel counts
    sized = np.flatnonzero((areas >= min_pixels - 0.5) & (areas <= cfg.max_mask_fraction * h * w))
    keep = sized[nms_grids(grid[sized], np.asarray(scores)[sized], cfg)]
    return paint_id_map(masks[keep], min_pixels)


def segments(id_map: np.ndarray) -> dict[int, np.ndarray]:
    """id → boolean mask for every non-zero id of a map."""
    return {int(i): id_map == i for i in np.unique(id_map) if i != 0}


# ---- generators -------------------------------------------------------------------------------------


class MaskGenerator(Protocol):
    def generate(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """uint8 H×W×3 image → (masks (N, H, W) bool, scores (N,))."""


@dataclass
class MaskSpec:
    """A parsed `--priors.masks` value."""

    kind: str
    """`sam2`, `sam`, `import-deva` or `import-gg`."""
    path: Path
    config: str | None = None

    @property
    def imported(self) -> bool:
        return self.kind.startswith("import-")

    def __str__(self) -> str:
        """The spec as `--priors.masks` takes it (what a run's config.json records)."""
        return f"{self.kind}:{self.path}" + (f",{self.config}" if self.config else "")


def parse_mask_spec(spec: str) -> MaskSpec:
    kind, _, rest = spec.partition(":")
    if kind == "sam2" and not rest:
        raise SadgsError(
            f"--priors.masks {spec!r}: SAM2 needs its checkpoint file: sam2:<checkpoint.pt>[,<config>] "
            f"(download e.g. sam2.1_hiera_large.pt from {SAM2_CHECKPOINTS_URL})"
        )
    if kind == "sam" and not rest:
        raise SadgsError(f"--priors.masks {spec!r}: SAM needs its checkpoint file: sam:<sam_vit_h_4b8939.pth> (from {SAM_CHECKPOINTS_URL})")
    if kind not in ("sam2", "sam", "import-deva", "import-gg") or not rest:
        raise SadgsError(
            f"--priors.masks {spec!r}: expected sam2:<checkpoint>[,<config>], sam:<checkpoint>, "
            "import-deva:<dir> or import-gg:<dir>"
        )
    if kind == "sam2":
        path, _, config = rest.partition(",")
        return MaskSpec(kind, Path(path).expanduser(), config or None)
    return MaskSpec(kind, Path(rest).expanduser())


def detect(generator: MaskGenerator, image: np.ndarray, cfg: PriorsConfig) -> np.ndarray:
    """One image → deduplicated id map."""
    masks, scores = generator.generate(image)
    return masks_to_id_map(masks, scores, cfg)
