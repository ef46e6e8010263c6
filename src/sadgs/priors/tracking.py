"""Object ids that stay the same across views: DEVA-style decoupled tracking, and imports of tracks made elsewhere.

Decoupled tracking (DEVA, Cheng et al. 2023): an image-level detector runs every `detect_every` frames;
in between, SAM2's video predictor propagates the current tracks. At a detection frame the new
detections are merged with the propagated masks by IoU (Hungarian matching, `iou_merge`):
  - a match continues the track, and the detection refreshes its mask;
  - an unmatched detection starts a new track, unless it matches the last appearance of a retired track
    (`reentry`), which then gets its old id back (DEVA gives it a new id, the failure the paper names);
  - a track whose propagated mask vanishes, or that no detection confirms `max_missed_detections`
    detection frames in a row, is retired.
The association (`TrackBook`, `track`) is pure: it sees masks and two callables, so it is tested on
synthetic sequences without SAM2.

Frame order: capture (name) order when the camera centres move smoothly in that order; otherwise (a step
between consecutive centres above `video_jump_ratio` times the median nearest-neighbour distance, which
in a video is the median step: the photos are not a video) a greedy nearest-neighbour chain through the
camera centres, starting at the first image by name.
"""

from __future__ import annotations

import tempfile
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Sequence

import numpy as np

from sadgs.config import PriorsConfig
from sadgs.errors import SadgsError, input_error
from sadgs.priors.formats import read_track_mask
from sadgs.priors.masks import grid_iou, mask_grid, segments

if TYPE_CHECKING:
    from sadgs.scene.types import Camera

Masks = dict[int, np.ndarray]
"""Track id → boolean H×W mask of one frame."""


# ---- frame order ------------------------------------------------------------------------------------


def frame_order(centers: np.ndarray, jump_ratio: float) -> tuple[list[int], bool]:
    """Order in which to track frames given camera centres in name order: (order, is_video)."""
    centers = np.asarray(centers, dtype=np.float64)
    n = len(centers)
    if n < 3:
        return list(range(n)), True
    steps = np.linalg.norm(np.diff(centers, axis=0), axis=1)
    distances = np.linalg.norm(centers[:, None] - centers[None], axis=-1)
    np.fill_diagonal(distances, np.inf)
    typical = float(np.median(distances.min(axis=1)))  # in a video: the median step between frames
    if typical <= 0:
        typical = float(np.median(steps))
    if typical <= 0 or steps.max() <= jump_ratio * typical:
        return list(range(n)), True
    visited = np.zeros(n, dtype=bool)
    order = [0]
    visited[0] = True
    for _ in range(n - 1):
        row = np.where(visited, np.inf, distances[order[-1]])
        nxt = int(np.argmin(row))
        order.append(nxt)
        visited[nxt] = True
    return order, False


# ---- association (pure) -----------------------------------------------------------------------------


@dataclass
class TrackBook:
    """Track state across frames: which ids are alive, how often they were missed, last appearances."""

    iou_merge: float = 0.5
    max_missed_detections: int = 2
    reentry: bool = True
    min_pixels: int = 1
    grid_resolution: int = 128
    next_id: int = 1
    missed: dict[int, int] = field(default_factory=dict)
    """Alive track id → detection frames in a row without a matching detection."""
    last_seen: dict[int, np.ndarray] = field(default_factory=dict)
    """Track id → grid of its last appearance (alive and retired tracks)."""
    events: list[tuple[int, str, int]] = field(default_factory=list)
    """(frame, "new" | "merge" | "reenter" | "retire", track id): what happened, for tests and the log."""

    @classmethod
    def from_config(cls, cfg: PriorsConfig, image_pixels: int) -> "TrackBook":
        """A track left with fewer pixels than the smallest detection (`min_mask_fraction`) has vanished."""
        min_pixels = max(1, int(round(cfg.min_mask_fraction * image_pixels)))
        return cls(cfg.iou_merge, cfg.max_missed_detections, cfg.reentry, min_pixels, cfg.nms_resolution)

    def _retire(self, frame: int, track_id: int) -> None:
        self.missed.pop(track_id, None)
        self.events.append((frame, "retire", track_id))

    def _finish(self, frame: int, masks: Masks) -> Masks:
        """Resolve overlaps (small on top), retire tracks left without pixels, remember appearances."""
        if not masks:
            return {}
        ids = list(masks)
        areas = np.array([masks[i].sum() for i in ids])
        raw = np.zeros(masks[ids[0]].shape, dtype=np.int32)
        for index in np.argsort(-areas, kind="stable"):
            raw[masks[ids[index]]] = ids[index]
        out = {i: m for i, m in segments(raw).items() if m.sum() >= self.min_pixels}
        for track_id in ids:
            if track_id not in out and track_id in self.missed:
                self._retire(frame, track_id)
        if out:
            grids = mask_grid(np.stack(list(out.values())), self.grid_resolution)
            for track_id, grid in zip(out, grids):
                self.last_seen[track_id] = grid
        return out

    def carry(self, frame: int, propagated: Masks) -> Masks:
        """A frame without detection: the propagated masks of alive tracks, vanished ones retired."""
        for track_id in list(self.missed):
            if track_id not in propagated or propagated[track_id].sum() < self.min_pixels:
                self._retire(frame, track_id)
        return self._finish(frame, {i: m for i, m in propagated.items() if i in self.missed})

    def update(self, frame: int, propagated: Masks, detections: Sequence[np.ndarray]) -> Masks:
        """A detection frame: merge detections with propagated tracks, start or revive tracks, retire."""
        from scipy.optimize import linear_sum_assignment

        for track_id in list(self.missed):
            if track_id not in propagated or propagated[track_id].sum() < self.min_pixels:
                self._retire(frame, track_id)
        alive = [i for i in propagated if i in self.missed]
        detections = [np.asarray(d, dtype=bool) for d in detections if np.asarray(d).sum() >= self.min_pixels]
        det_grids = mask_grid(np.stack(detections), self.grid_resolution) if detections else None
        out: Masks = {}
        unmatched = list(range(len(detections)))
        if alive and detections:
            prop_grids = mask_grid(np.stack([propagated[i] for i in alive]), self.grid_resolution)
            iou = grid_iou(det_grids, prop_grids)
            rows, cols = linear_sum_assignment(-iou)
            for r, c in zip(rows, cols):
                if iou[r, c] >= self.iou_merge:
                    out[alive[c]] = detections[r]
                    self.missed[alive[c]] = 0
                    unmatched.remove(r)
                    self.events.append((frame, "merge", alive[c]))
        for track_id in alive:
            if track_id in out:
                continue
            self.missed[track_id] += 1
            if self.missed[track_id] >= self.max_missed_detections:
                self._retire(frame, track_id)
            else:
                out[track_id] = propagated[track_id]
        retired = [i for i in self.last_seen if i not in self.missed]
        if self.reentry and unmatched and retired:
            iou = grid_iou(det_grids[unmatched], np.stack([self.last_seen[i] for i in retired]))
            rows, cols = linear_sum_assignment(-iou)
            revived = []
            for r, c in zip(rows, cols):
                if iou[r, c] >= self.iou_merge:
                    out[retired[c]] = detections[unmatched[r]]
                    self.missed[retired[c]] = 0
                    revived.append(unmatched[r])
                    self.events.append((frame, "reenter", retired[c]))
            unmatched = [u for u in unmatched if u not in revived]
        for u in unmatched:
            track_id = self.next_id
            self.next_id += 1
            out[track_id] = detections[u]
            self.missed[track_id] = 0
            self.events.append((frame, "new", track_id))
        return self._finish(frame, out)


Propagate = Callable[[int, Masks, int], list[Masks]]
"""propagate(start frame, masks at start, n) → masks of frames start+1 .. start+n."""


def track(
    n_frames: int,
    detect: Callable[[int], Sequence[np.ndarray]],
    propagate: Propagate,
    book: TrackBook,
    detect_every: int,
    progress: Callable[[int], None] | None = None,
) -> list[Masks]:
    """Decoupled tracking over frames 0..n-1 (in tracking order): detect every k frames, propagate between."""
    if detect_every < 1:
        raise SadgsError(f"--priors.detect-every {detect_every}: must be at least 1")
    frames: list[Masks] = [{} for _ in range(n_frames)]
    propagated: Masks = {}
    for start in range(0, n_frames, detect_every):
        frames[start] = book.update(start, propagated, detect(start))
        if progress:
            progress(1)
        end = min(start + detect_every, n_frames - 1)
        if end <= start:
            break
        ahead = propagate(start, frames[start], end - start) if frames[start] else [{} for _ in range(end - start)]
        for offset, masks in enumerate(ahead, start=1):
            t = start + offset
            if t == start + detect_every:
                propagated = masks
            else:
                frames[t] = book.carry(t, masks)
                if progress:
                    progress(1)
    return frames


def id_maps(frames: list[Masks], shape: tuple[int, int]) -> list[np.ndarray]:
    """Per-frame track masks (disjoint after `TrackBook`) → int32 id maps."""
    out = []
    for masks in frames:
        ids = np.zeros(shape, dtype=np.int32)
        for track_id, mask in masks.items():
            ids[mask] = track_id
        out.append(ids)
    return out


def compact_tracks(maps: Sequence[np.ndarray]) -> tuple[list[np.ndarray], dict[int, int]]:
    """Renumber ids to 1..K consistently across frames, in order of first appearance: (maps, old → new)."""
    mapping: dict[int, int] = {}
    for ids in maps:
        values, first = np.unique(ids, return_index=True)
        for value in values[np.argsort(first)]:
            if value != 0 and int(value) not in mapping:
                mapping[int(value)] = len(mapping) + 1
    if not mapping:
        return [np.asarray(m, dtype=np.int32) for m in maps], {}
    keys = np.array(sorted(mapping), dtype=np.int64)
    vals = np.array([mapping[k] for k in keys], dtype=np.int32)
    out = []
    for ids in maps:
        flat = np.asarray(ids, dtype=np.int64).ravel()
        pos = np.searchsorted(keys, flat)
        pos = np.clip(pos, 0, len(keys) - 1)
        hit = keys[pos] == flat
        out.append(np.where(hit, vals[pos], 0).astype(np.int32).reshape(np.shape(ids)))
    return out, mapping


# ---- SAM2 video propagation -------------------------------------------------------------------------


class Sam2Propagator:
    """`Propagate` through SAM2's video predictor: frames written as a JPEG folder in tracking order."""

    def __init__(self, predictor, frames: Sequence[np.ndarray], workdir: Path | None = None):
        from PIL import Image

        self.predictor = predictor
        self._tmp = tempfile.TemporaryDirectory(prefix="sadgs-frames-", dir=workdir)
        for index, frame in enumerate(frames):
            Image.fromarray(frame).save(Path(self._tmp.name) / f"{index:05d}.jpg", quality=95)
        self.state = predictor.init_state(self._tmp.name, offload_video_to_cpu=True)

    def close(self) -> None:
        self._tmp.cleanup()

    def __call__(self, start: int, masks: Masks, n: int) -> list[Masks]:
        import torch

        out: list[Masks] = [{} for _ in range(n)]
        if not masks:
            return out
        with torch.inference_mode():
            self.predictor.reset_state(self.state)
            for track_id, mask in masks.items():
                self.predictor.add_new_mask(self.state, frame_idx=start, obj_id=int(track_id), mask=mask)
            for t, obj_ids, logits in self.predictor.propagate_in_video(
                self.state, start_frame_idx=start, max_frame_num_to_track=n
            ):
                if t == start:
                    continue
                scores = logits[:, 0].float().cpu().numpy()
                best = scores.argmax(axis=0)
                foreground = scores.max(axis=0) > 0
                out[t - start - 1] = {int(i): (best == k) & foreground for k, i in enumerate(obj_ids)}
        return out


# ---- imports ----------------------------------------------------------------------------------------


def check_mask_aspect(shape: tuple[int, int], width: int, height: int, path: Path) -> None:
    """A mask of another size is resized, but one of another aspect ratio belongs to other images: an error."""
    h, w = shape
    if abs(w / h - width / height) > 0.02 * (width / height):
        raise input_error(
            path,
            f"mask size {w}×{h} matches no image size (the image is {width}×{height}: the aspect ratio differs)",
            "make the masks from the same images",
        )


def resize_ids(ids: np.ndarray, width: int, height: int, path: Path) -> np.ndarray:
    """Nearest-neighbour resize of an id map to width×height; an aspect ratio that differs is an error."""
    h, w = ids.shape
    if (w, h) == (width, height):
        return ids
    check_mask_aspect((h, w), width, height, path)
    from PIL import Image

    return np.asarray(Image.fromarray(ids.astype(np.int32), mode="I").resize((width, height), Image.NEAREST)).astype(np.int32)


def find_mask_file(directory: Path, stem: str) -> Path | None:
    for candidate in (directory / f"{stem}.png", directory / "Annotations" / f"{stem}.png"):
        if candidate.is_file():
            return candidate
    return None


def check_imported_masks(directory: Path, cameras: Sequence[Camera]) -> set[int]:
    """Check an imported mask folder against the scene before any long work: every training image has a
    mask, and every mask of a view reads and has its image's aspect ratio. Returns the ids the masks hold
    (held-out views included, where they have masks), to check a descriptions file against."""
    directory = Path(directory)
    if not directory.is_dir():
        raise input_error(directory, "mask folder not found", "give the folder of <image stem>.png masks")
    train = [c for c in cameras if c.split == "train"]
    missing = [c for c in train if find_mask_file(directory, Path(c.name).stem) is None]
    if missing:
        raise input_error(
            directory / f"{Path(missing[0].name).stem}.png",
            f"no tracked mask for training image {missing[0].name} ({len(missing)} of {len(train)} have none)",
            "every training image needs a mask named after it",
        )
    ids: set[int] = set()
    for camera in cameras:
        path = find_mask_file(directory, Path(camera.name).stem)
        if path is None:
            continue  # a held-out view without a mask: it gets no priors anyway
        mask = read_track_mask(path)
        check_mask_aspect(mask.shape, camera.width, camera.height, path)
        # bincount is ~4x faster than np.unique on 8/16-bit ids (1.5 vs 6 ms at 960×544); DEVA's long ids need the sort
        present = np.flatnonzero(np.bincount(mask.ravel())) if mask.max(initial=0) < 1 << 17 else np.unique(mask)
        ids.update(int(v) for v in present if v != 0)
    return ids


def import_tracks(
    directory: Path, kind: str, stems: Sequence[str], sizes: Sequence[tuple[int, int]]
) -> tuple[list[np.ndarray], dict[int, int]]:
    """Read tracked masks made elsewhere, one per image stem, at the given (width, height) sizes.

    `kind` is `import-deva` (RGB long ids, renumbered to 1..K across frames; the returned mapping gives
    DEVA id → sadgs id) or `import-gg` (Gaussian Grouping's 8-bit `object_mask/`, ids kept as they are so
    descriptions keyed by them still apply; the mapping is the identity)."""
    directory = Path(directory)
    if not directory.is_dir():
        raise input_error(directory, "mask folder not found", "give the folder of <image stem>.png masks")
    maps = []
    resized = 0
    for stem, (width, height) in zip(stems, sizes):
        path = find_mask_file(directory, stem)
        if path is None:
            raise input_error(directory / f"{stem}.png", "no tracked mask for this image", "every training image needs one")
        ids = read_track_mask(path)
        if ids.shape != (height, width):
            resized += 1
        maps.append(resize_ids(ids, width, height, path))
    if resized:
        warnings.warn(
            f"{directory}: {resized} of {len(maps)} masks differ in size from the training images; "
            "resized with nearest-neighbour",
            stacklevel=2,
        )
    if kind == "import-deva":
        return compact_tracks(maps)
    ids_present = sorted({int(v) for m in maps for v in np.unique(m) if v != 0})
    return maps, {i: i for i in ids_present}
