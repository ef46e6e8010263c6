"""Pure-PyTorch tile compositing: the reference every other backend is checked against.

Per camera, Gaussian–tile pairs are listed and depth-sorted exactly as gsplat's `isect_tiles` does; tiles are
then processed in chunks (a few million pixel–Gaussian entries at a time) so memory is bounded by the number of
pairs, never by H·W·N. Blending follows gsplat's classic kernel: alpha = min(0.999, o·exp(−σ)) at pixel
centres, fragments with alpha < 1/255 (or σ < 0) skipped, and a pixel stops at the first fragment whose
T·(1−alpha) would be ≤ 1e-4 (that fragment is not blended). Autograd provides the backward.
Its projection is the reference `projection.project`. Gaussian data is gathered with `index_select`, whose
backward (`index_add_`) sums in index order, so the gradients are the same run to run: the backward of `x[ids]`
(`index_put_` with accumulation) adds float32 from several threads with atomics.
"""

from __future__ import annotations

import torch

from .backend import Composite
from .projection import ALPHA_THRESHOLD, project, tile_ranges

TILE_SIZE = 16
TRANSMITTANCE_MIN = 1e-4
CHUNK_ENTRIES = 1 << 22
"""Pixel × Gaussian entries evaluated per chunk of tiles (bounds the size of each temporary)."""

__all__ = ["TILE_SIZE", "composite", "project", "tile_pairs"]


def gather(rows: torch.Tensor, ids: torch.Tensor) -> torch.Tensor:
    """`rows[ids]` with a deterministic backward (see the module docstring)."""
    return rows.index_select(0, ids.reshape(-1)).reshape(ids.shape + rows.shape[1:])


def tile_pairs(
    means2d: torch.Tensor, radii: torch.Tensor, depths: torch.Tensor, width: int, height: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Gaussian ids of all (tile, Gaussian) pairs of one camera, grouped by tile and depth-sorted within it.

    Returns (gaussian_ids (P,), tile_offsets (n_tiles + 1,)). Ties in depth keep the Gaussian order.
    """
    device = means2d.device
    tiles_x = (width + TILE_SIZE - 1) // TILE_SIZE
    tiles_y = (height + TILE_SIZE - 1) // TILE_SIZE
    n_tiles = tiles_x * tiles_y
    boxes = tile_ranges(means2d, radii, TILE_SIZE, tiles_x, tiles_y)
    box_w = boxes[:, 1] - boxes[:, 0]
    counts = box_w * (boxes[:, 3] - boxes[:, 2])
    order = torch.argsort(depths.detach(), stable=True)
    order = order[counts[order] > 0]
    counts_sorted = counts[order]
    gaussian_ids = torch.repeat_interleave(order, counts_sorted)
    starts = torch.cumsum(counts_sorted, 0) - counts_sorted
    local = torch.arange(gaussian_ids.numel(), device=device) - torch.repeat_interleave(starts, counts_sorted)
    w = box_w[gaussian_ids]
    tile_x = boxes[gaussian_ids, 0] + local % w.clamp_min(1)
    tile_y = boxes[gaussian_ids, 2] + local // w.clamp_min(1)
    tile_ids = tile_y * tiles_x + tile_x
    by_tile = torch.argsort(tile_ids, stable=True)
    gaussian_ids = gaussian_ids[by_tile]
    tile_counts = torch.bincount(tile_ids, minlength=n_tiles)
    offsets = torch.zeros(n_tiles + 1, dtype=torch.long, device=device)
    offsets[1:] = torch.cumsum(tile_counts, 0)
    return gaussian_ids, offsets


def composite_camera(
    means2d: torch.Tensor,
    conics: torch.Tensor,
    opacities: torch.Tensor,
    values: torch.Tensor,
    radii: torch.Tensor,
    depths: torch.Tensor,
    width: int,
    height: int,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Blend one camera's N Gaussians front to back: (H, W, D) values and (H, W, 1) alpha, no background."""
    device, dtype = means2d.device, means2d.dtype
    n_channels = values.shape[-1]
    tiles_x = (width + TILE_SIZE - 1) // TILE_SIZE
    tiles_y = (height + TILE_SIZE - 1) // TILE_SIZE
    n_tiles = tiles_x * tiles_y
    pixels = TILE_SIZE * TILE_SIZE
    gaussian_ids, offsets = tile_pairs(means2d, radii, depths, width, height)
    tile_counts = offsets[1:] - offsets[:-1]
    busy = torch.nonzero(tile_counts > 0).flatten()
    busy = busy[torch.argsort(tile_counts[busy], stable=True)]  # similar sizes share a chunk: little padding

    local_y, local_x = torch.meshgrid(
        torch.arange(TILE_SIZE, device=device), torch.arange(TILE_SIZE, device=device), indexing="ij"
    )
    local_x = local_x.reshape(-1).to(dtype) + 0.5
    local_y = local_y.reshape(-1).to(dtype) + 0.5

    tile_outputs: list[torch.Tensor] = []
    tile_index: list[torch.Tensor] = []
    counts_cpu = tile_counts[busy].tolist()
    start = 0
    while start < len(counts_cpu):
        end = start + 1
        while end < len(counts_cpu) and (end + 1 - start) * pixels * counts_cpu[end] <= CHUNK_ENTRIES:
            end += 1
        longest = counts_cpu[end - 1]
        tiles = busy[start:end]
        slot = torch.arange(longest, device=device)
        present = slot[None, :] < tile_counts[tiles][:, None]  # (T, M)
        pair = (offsets[tiles][:, None] + slot[None, :]).clamp(max=max(gaussian_ids.numel() - 1, 0))
        ids = torch.where(present, gaussian_ids[pair], torch.zeros_like(pair))  # (T, M)
        px = ((tiles % tiles_x) * TILE_SIZE).to(dtype)[:, None] + local_x[None, :]  # (T, 256)
        py = ((tiles // tiles_x) * TILE_SIZE).to(dtype)[:, None] + local_y[None, :]
        mean = gather(means2d, ids)  # (T, M, 2)
        conic = gather(conics, ids)  # (T, M, 3)
        dx = mean[:, None, :, 0] - px[:, :, None]  # (T, 256, M)
        dy = mean[:, None, :, 1] - py[:, :, None]
        sigma = 0.5 * (conic[:, None, :, 0] * dx * dx + conic[:, None, :, 2] * dy * dy) + conic[:, None, :, 1] * dx * dy
        alpha = torch.clamp(gather(opacities, ids)[:, None, :] * torch.exp(-sigma), max=0.999)
        keep = present[:, None, :] & (sigma >= 0) & (alpha >= ALPHA_THRESHOLD)
        alpha = torch.where(keep, alpha, torch.zeros_like(alpha))
        after = torch.cumprod(1.0 - alpha, dim=-1)  # T after each fragment
        before = torch.cat([torch.ones_like(after[..., :1]), after[..., :-1]], dim=-1)
        # `after` never increases along a pixel's list, so the blended fragments are exactly those with after > 1e-4.
        weights = torch.where(after.detach() > TRANSMITTANCE_MIN, alpha * before, torch.zeros_like(alpha))
        blended = torch.einsum("tpm,tmd->tpd", weights, gather(values, ids))
        alpha_sum = weights.sum(-1, keepdim=True)
        tile_outputs.append(torch.cat([blended, alpha_sum], dim=-1))
        tile_index.append(tiles)
        start = end

    flat = torch.zeros(n_tiles, pixels, n_channels + 1, device=device, dtype=dtype)
    if tile_outputs:
        flat = flat.index_copy(0, torch.cat(tile_index), torch.cat(tile_outputs))
    image = flat.reshape(tiles_y, tiles_x, TILE_SIZE, TILE_SIZE, n_channels + 1).permute(0, 2, 1, 3, 4)
    image = image.reshape(tiles_y * TILE_SIZE, tiles_x * TILE_SIZE, n_channels + 1)[:height, :width]
    return image[..., :n_channels], image[..., n_channels:]


def composite(
    means2d: torch.Tensor,
    conics: torch.Tensor,
    opacities: torch.Tensor,
    values: torch.Tensor,
    radii: torch.Tensor,
    depths: torch.Tensor,
    width: int,
    height: int,
) -> Composite:
    """All cameras: inputs (C, N, ·); the depths are blended as one more channel of the values."""
    blended, alphas = [], []
    with_depth = torch.cat([values, depths[..., None]], dim=-1)
    for cam in range(means2d.shape[0]):
        color, alpha = composite_camera(
            means2d[cam], conics[cam], opacities[cam], with_depth[cam], radii[cam], depths[cam], width, height
        )
        blended.append(color)
        alphas.append(alpha)
    rendered = torch.stack(blended)
    return Composite(rendered[..., :-1], rendered[..., -1:], torch.stack(alphas))
