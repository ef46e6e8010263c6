"""Polygons for the LERF-OVS labels: the outer contour of a mask's largest connected component."""

from __future__ import annotations

import numpy as np
from scipy import ndimage

# The 8 neighbours in clockwise order (image rows grow downwards), starting west.
_RING = [(0, -1), (-1, -1), (-1, 0), (-1, 1), (0, 1), (1, 1), (1, 0), (1, -1)]
_INDEX = {offset: i for i, offset in enumerate(_RING)}


def largest_component(mask: np.ndarray) -> np.ndarray:
    """The largest 8-connected component of a boolean mask (ties: the first in raster order)."""
    labels, n = ndimage.label(mask, structure=np.ones((3, 3), dtype=bool))
    if n <= 1:
        return labels > 0
    sizes = np.bincount(labels.ravel())[1:]
    return labels == (int(np.argmax(sizes)) + 1)


def outer_contour(component: np.ndarray) -> list[tuple[int, int]]:
    """Boundary pixels of one 8-connected component, clockwise, as (x = column, y = row).

    Moore-neighbour tracing with Jacob's stopping rule. Filling the polygon through these pixel centres
    (as `cv2.fillPoly` does in the LERF evaluation) gives back the component with its holes filled."""
    rows, cols = np.nonzero(component)
    if rows.size == 0:
        return []
    height, width = component.shape
    padded = np.pad(component, 1).astype(bool)
    stride = width + 2
    flat = padded.ravel().tolist()
    start = (int(rows[0]) + 1, int(cols[0]) + 1)  # first pixel in raster order; its west neighbour is empty
    p, back = start, (start[0], start[1] - 1)
    contour = [(start[1] - 1, start[0] - 1)]
    first_state = None
    while True:
        k0 = _INDEX[(back[0] - p[0], back[1] - p[1])]
        for step in range(1, 9):
            k = (k0 + step) % 8
            q = (p[0] + _RING[k][0], p[1] + _RING[k][1])
            if flat[q[0] * stride + q[1]]:
                prev = (k - 1) % 8
                back = (p[0] + _RING[prev][0], p[1] + _RING[prev][1])
                p = q
                break
        else:  # an isolated pixel
            return contour
        # The next move depends only on (pixel, backtrack): the trace has closed when the state after the
        # first move comes round again (the pixel before it is the start, already listed first).
        if first_state is None:
            first_state = (p, back)
        elif (p, back) == first_state:
            if len(contour) > 1 and contour[-1] == contour[0]:
                contour.pop()
            return contour
        contour.append((p[1] - 1, p[0] - 1))
        if len(contour) > 4 * height * width:  # cannot happen for a valid trace; guards an endless loop
            raise RuntimeError("contour tracing did not close")


def drop_collinear(contour: list[tuple[int, int]]) -> list[tuple[int, int]]:
    """Remove vertices where the pixel step does not change direction. The removed vertices lie on the
    remaining segments, so the polygon, and any fill of it, is unchanged; the label files get much shorter."""
    n = len(contour)
    if n < 3:
        return contour
    keep = []
    for i in range(n):
        (x0, y0), (x1, y1), (x2, y2) = contour[i - 1], contour[i], contour[(i + 1) % n]
        if (x1 - x0, y1 - y0) != (x2 - x1, y2 - y1):
            keep.append(contour[i])
    return keep or contour[:1]


def mask_polygon_and_bbox(mask: np.ndarray) -> tuple[list[tuple[int, int]], tuple[int, int, int, int]]:
    """LERF polygon (outer contour of the largest component) and bbox x1, y1, x2, y2 (inclusive) of a mask."""
    rows, cols = np.nonzero(mask)
    bbox = (int(cols.min()), int(rows.min()), int(cols.max()), int(rows.max()))
    return drop_collinear(outer_contour(largest_component(mask))), bbox



def upscale_mask(mask: np.ndarray, scale: int) -> np.ndarray:
    """Nearest-neighbour upscaling: pixel (r, c) becomes the block [s·r, s·r+s) × [s·c, s·c+s)."""
    return mask if scale == 1 else np.kron(mask, np.ones((scale, scale), dtype=bool))
