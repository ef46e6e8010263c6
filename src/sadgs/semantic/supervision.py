"""What the semantic stage learns from: tracked masks turned into per-pixel anchor indices, and targets.

Mask ids and anchor ids are matched here, once, with these rules:
  - a mask id without an anchor (the tracker saw an object that no description names) is treated as
    background for SAD: its pixels are left out of Ω (no L_sad, never a GSFL candidate, never a relabel
    target). They are not pulled to the background target either (only id 0 is), since they are objects
    of unknown name rather than known background. A warning lists the ids.
  - an anchor id that no training mask contains has no pixels to supervise; it is dropped (with a
    warning) so that GSFL can never relabel a pixel to an object the tracker never saw.
  - a mask whose size is not its camera's, or a training view without a mask, is a one-line error.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sadgs.errors import input_error
from sadgs.priors.formats import read_track_mask
from sadgs.scene.types import Camera

BACKGROUND = -1
"""Label index of pixels outside Ω (tracker background, or a mask id without an anchor)."""


class SadgsWarning(UserWarning):
    """Input that the stage can train on but the user should know about."""


def warn(message: str) -> None:
    warnings.warn(message, SadgsWarning, stacklevel=2)


def mask_path(mask_dir: Path, camera: Camera) -> Path:
    return Path(mask_dir) / f"{Path(camera.name).stem}.png"


def read_masks(mask_dir: Path, cameras: list[Camera]) -> dict[str, np.ndarray]:
    """Each camera's tracked-mask ids (H×W int32), checked against the camera's size."""
    masks: dict[str, np.ndarray] = {}
    for camera in cameras:
        path = mask_path(mask_dir, camera)
        if not path.is_file():
            raise input_error(path, f"no tracked mask for view {camera.name}", "rerun `sadgs priors`")
        ids = read_track_mask(path)
        if ids.shape != (camera.height, camera.width):
            raise input_error(
                path,
                f"mask is {ids.shape[1]}×{ids.shape[0]} but camera {camera.name} is {camera.width}×{camera.height}",
                "masks must be made at the resolution the run trains at (check --data.downscale)",
            )
        masks[camera.name] = ids
    return masks


@dataclass
class LabelMaps:
    """Per-view anchor-index maps (H×W int64, BACKGROUND outside Ω) and the anchors that are kept."""

    track_ids: list[int]
    """Track id of each kept anchor, in anchor-index order."""
    anchor_rows: list[int]
    """Row of each kept anchor in the loaded anchor table."""
    labels: dict[str, np.ndarray]
    unanchored_ids: list[int]
    """Mask ids without an anchor (trained as background)."""
    unused_ids: list[int]
    """Anchor ids absent from every training mask (dropped)."""


def build_label_maps(masks: dict[str, np.ndarray], anchor_ids: list[int], source: Path | str) -> LabelMaps:
    """Match mask ids to anchors under the module's rules; warn about what is excluded."""
    present: set[int] = set()
    for ids in masks.values():
        present.update(int(v) for v in np.unique(ids))
    present.discard(0)
    kept_rows = [row for row, track in enumerate(anchor_ids) if track in present]
    kept_ids = [anchor_ids[row] for row in kept_rows]
    unused = sorted(set(anchor_ids) - present)
    unanchored = sorted(present - set(anchor_ids))
    if not kept_ids:
        raise input_error(
            source, "no anchor id occurs in any training mask", "the descriptions and masks must use the same track ids"
        )
    if unused:
        warn(f"{source}: anchors for track ids {unused} have no pixel in any training mask; ignored")
    if unanchored:
        warn(f"{source}: mask ids {unanchored} have no anchor; their pixels are left out of Ω (background for SAD)")
    index_of = {track: i for i, track in enumerate(kept_ids)}
    labels: dict[str, np.ndarray] = {}
    for name, ids in masks.items():
        values, inverse = np.unique(ids, return_inverse=True)
        lut = np.array([index_of.get(int(v), BACKGROUND) for v in values], dtype=np.int64)
        labels[name] = lut[inverse.reshape(ids.shape)]
    return LabelMaps(kept_ids, kept_rows, labels, unanchored, unused)


def _view_lookup(cameras: list[Camera]) -> dict[str, int]:
    """Image name and stem → position in trajectory order (the scene's cameras sorted by name)."""
    lookup: dict[str, int] = {}
    for i, camera in enumerate(cameras):
        lookup[camera.name] = i
        lookup.setdefault(Path(camera.name).stem, i)
    return lookup


def per_view_texts(
    descriptions: dict[int, list[dict[str, str]]], track_ids: list[int], all_cameras: list[Camera], source: Path | str
) -> list[list[list[str]]]:
    """For every camera (trajectory order) and kept track: the texts that supervise its pixels.

    A view's own descriptions of the track when it has any; otherwise those of the nearest described view
    in trajectory order (position in the name-sorted camera list; a tie goes to the earlier view). So
    every view gets a target from the view whose appearance of the object is closest in time.
    """
    lookup = _view_lookup(all_cameras)
    table: list[list[list[str]]] = [[[] for _ in track_ids] for _ in all_cameras]
    for k, track in enumerate(track_ids):
        by_view: dict[int, list[str]] = {}
        unknown = []
        for entry in descriptions.get(track, []):
            position = lookup.get(entry["view"], lookup.get(Path(entry["view"]).stem))
            if position is None:
                unknown.append(entry["view"])
            else:
                by_view.setdefault(position, []).append(entry["text"])
        if unknown:
            warn(f"{source}: track {track} is described in views {sorted(set(unknown))} that are not in the scene; ignored")
        if not by_view:
            raise input_error(source, f"track {track} has no description of a view in the scene", "rerun `sadgs priors`")
        described = np.array(sorted(by_view))
        for position in range(len(all_cameras)):
            nearest = int(described[np.argmin(np.abs(described - position))])  # argmin picks the earlier on a tie
            table[position][k] = by_view[nearest]
    return table

