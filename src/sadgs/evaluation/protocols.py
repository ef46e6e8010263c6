"""The published open-vocabulary evaluation protocols, applied to relevancy maps (see design/protocols.md §1-3).

Every protocol scores maps of shape H×W or L×H×W (L feature levels, LangSplat's three SAM levels) against
`FrameLabels`. SAD-GS has one field, so L = 1 and the level rules are moot for it; they are implemented so
that other methods' multi-level maps are scored as their own papers score them.

- `lerf-ovs` (LangSplat `eval/evaluate_iou_loc.py`): localization = 30×30 box filter of the relevancy, the
  level with the highest maximum, hit if any pixel equal to that maximum lies in any box of the category
  (inclusive); accuracy = hits / Σ_frames #categories. mIoU: v = ½(box30(rel) + rel), min-max with +1e-9,
  clip(2x − 1, 0, 1) > 0.4, `smooth()` 7×7 majority filter, IoU with the polygon mask; level = argmax max(v);
  mean over (frame, query) pairs.
- `lerf-ovs-v2` (LangSplatV2 `eval_lerf.py`): the same with a 29×29 average pool (padding not counted) in
  place of the box filter and `AvgPool(7) > 0.5` in place of `smooth()`; the pool is torch's float32
  `avg_pool2d`, so masks and tied maxima come out as in LangSplatV2's own float32 run.
- `mip360-gags` (GAGS `evaluate_iou_loc.py`): `lerf-ovs` on a single level.
- `3d-ovs` (3D-OVS `renderer.py::evaluation_segmentation_test`): closed set; each pixel takes the class
  (alphabetical order) with the highest score, per-class IoU as sklearn `jaccard_score(average=None)` (0 when
  a class is absent from both), mIoU = mean over (frame, class), accuracy = exact one-hot row match.
- `3d-ovs-v2` (LangSplatV2 `eval_3d_ovs.py`): open; `lerf-ovs-v2`'s mask with threshold 0.25; level =
  argmax of the mean of v inside the mask over levels 1..L−1 (level 0 scores 0, as in the original loop).
  The original's `room` special case (an extra 'wood table' prompt OR-ed into 'wood wall') is not applied.

The thresholds and window sizes below define the published metrics and are not tunable, so they live here
with the protocol rather than in `sadgs.config`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Literal, Optional

import numpy as np

from sadgs.errors import SadgsError
from sadgs.evaluation.aggregation import QUERY_MEAN, mean_of_means
from sadgs.evaluation.filters import (
    average_pool_29,
    average_pool_majority,
    box_filter_30,
    iou,
    majority_smooth,
)
from sadgs.evaluation.labels import CategoryLabel, FrameLabels, read_lerf_labels, read_ovs3d_labels


@dataclass(frozen=True)
class Protocol:
    """One published protocol: which filters, threshold, level rule and label reader it uses."""

    name: str
    summary: str
    labels: Literal["lerf", "ovs", "langsplat-v2"]
    """Label reader: LERF-OVS JSON, or 3D-OVS masks read the way 3D-OVS or LangSplatV2 reads them."""
    closed_set: bool = False
    """3D-OVS original: argmax over classes instead of a thresholded mask per query."""
    single_level: bool = False
    """Refuse L×H×W maps with L > 1 (GAGS and 3D-OVS score one field)."""
    prefilter: Literal["box30", "pool29"] = "box30"
    """Open protocols: LangSplat's 30×30 filter2D or LangSplatV2's 29×29 average pool."""
    majority: Literal["smooth", "pool7"] = "smooth"
    """Open protocols: LangSplat's `smooth()` or LangSplatV2's AvgPool(7) > 0.5."""
    threshold: float = 0.4
    """Open protocols: mask = clip(2·minmax(v) − 1, 0, 1) > threshold."""
    level_rule: Literal["max", "mean-in-mask"] = "max"
    localization: bool = False


PROTOCOLS: dict[str, Protocol] = {
    p.name: p
    for p in [
        Protocol("lerf-ovs", "LERF-OVS, LangSplat: mIoU (thresh 0.4, smooth()) + localization (box 30)",
                 "lerf", localization=True),
        Protocol("lerf-ovs-v2", "LERF-OVS, LangSplatV2: mIoU (thresh 0.4, AvgPool 29/7) + localization (AvgPool 29)",
                 "lerf", prefilter="pool29", majority="pool7", localization=True),
        Protocol("mip360-gags", "Mip-NeRF360-OVS, GAGS: single-level LangSplat mIoU + localization",
                 "lerf", single_level=True, localization=True),
        Protocol("3d-ovs", "3D-OVS original: closed-set argmax over sorted classes, sklearn per-class IoU + accuracy",
                 "ovs", closed_set=True, single_level=True),
        Protocol("3d-ovs-v2", "3D-OVS, LangSplatV2: open mIoU (thresh 0.25, AvgPool 29/7, level = mean inside mask)",
                 "langsplat-v2", prefilter="pool29", majority="pool7", threshold=0.25, level_rule="mean-in-mask"),
    ]
}


def get_protocol(name: str) -> Protocol:
    if name not in PROTOCOLS:
        raise SadgsError(f"unknown protocol {name!r} (choose one of: {', '.join(PROTOCOLS)})")
    return PROTOCOLS[name]


def read_protocol_labels(protocol: Protocol, label_dir: Path | str, size: Optional[tuple[int, int]] = None) -> list[FrameLabels]:
    """Read the labels in the format and with the resizing the protocol's peer uses.

    LERF-OVS labels fix the evaluation size (renders must match them); 3D-OVS masks are resized to `size`
    = (height, width) of the renders, or kept at PNG size when it is None."""
    if protocol.labels == "lerf":
        return read_lerf_labels(label_dir)
    return read_ovs3d_labels(label_dir, size=size, style=protocol.labels)


@dataclass
class QueryScore:
    """The score of one (frame, query) pair."""

    category: str
    iou: float
    hit: Optional[bool]
    """Localization hit; None for protocols without localization."""
    level: int
    """Level whose mask gave the IoU (−1 when the map is missing)."""
    localization_level: Optional[int]
    missing: bool
    """The map was absent and the pair scored 0 (IoU 0, miss)."""


@dataclass
class FrameScore:
    frame: str
    index: int
    queries: list[QueryScore]
    accuracy: Optional[float] = None
    """3D-OVS pixel accuracy of the frame (exact one-hot match); None for open protocols."""


@dataclass
class ProtocolResult:
    """All scores of one protocol on one label set, with the totals the papers report.

    `miou` and `localization_accuracy` are the protocol's own numbers: the *query mean*, every labelled
    (frame, query) pair one sample, as the peers' evaluation code scores a scene (and so the number a scene has
    in their per-scene tables). `frame_mean()` is the other aggregation, each frame counting once
    (`sadgs.evaluation.aggregation`)."""

    protocol: str
    frames: list[FrameScore]

    @property
    def pairs(self) -> list[QueryScore]:
        return [q for f in self.frames for q in f.queries]

    @property
    def miou(self) -> float:
        """Mean IoU over all (frame, query) pairs, as every peer computes it: the query mean, not a mean of frame means."""
        pairs = self.pairs
        return float(np.mean([q.iou for q in pairs])) if pairs else float("nan")

    @property
    def localization_accuracy(self) -> Optional[float]:
        """Hits / Σ_frames #categories (LangSplat), or None for protocols without localization."""
        pairs = self.pairs
        if not pairs or pairs[0].hit is None:
            return None
        return sum(bool(q.hit) for q in pairs) / len(pairs)

    @property
    def pixel_accuracy(self) -> Optional[float]:
        """3D-OVS accuracy: mean over frames of the exact-row-match rate, or None for open protocols."""
        values = [f.accuracy for f in self.frames if f.accuracy is not None]
        return float(np.mean(values)) if values else None

    def frame_mean(self) -> dict[str, float | int | None]:
        """The mean over frames of each frame's mean IoU and hit rate (frames without queries left out), with the
        number of frames; no peer reports it, it differs from the query mean when frames hold different numbers
        of queries."""
        scored = [f for f in self.frames if f.queries]
        localizes = bool(scored) and scored[0].queries[0].hit is not None
        return {
            "miou": mean_of_means([float(np.mean([q.iou for q in f.queries])) for f in scored]),
            "localization_accuracy": mean_of_means([sum(bool(q.hit) for q in f.queries) / len(f.queries)
                                                    for f in scored]) if localizes else None,
            "frames": len(scored),
        }

    @property
    def n_missing(self) -> int:
        return sum(q.missing for q in self.pairs)

    def per_category(self) -> dict[str, dict[str, float | int | None]]:
        """Mean IoU, hit rate and pair count per query text over the frames it is labelled in."""
        grouped: dict[str, list[QueryScore]] = {}
        for q in self.pairs:
            grouped.setdefault(q.category, []).append(q)
        return {
            name: {
                "miou": float(np.mean([q.iou for q in qs])),
                "localization_accuracy": None if qs[0].hit is None else sum(bool(q.hit) for q in qs) / len(qs),
                "pairs": len(qs),
            }
            for name, qs in grouped.items()
        }

    def summary(self) -> dict[str, Any]:
        """The totals of `eval/*.json`: `miou` and `localization_accuracy` are the query mean over the `pairs`
        (frame, query) pairs (`aggregation` says so), `frame_mean` holds the frame mean and its frame count."""
        return {
            "protocol": self.protocol,
            "frames": len(self.frames),
            "pairs": len(self.pairs),
            "miou": self.miou if self.pairs else None,
            "localization_accuracy": self.localization_accuracy,
            "pixel_accuracy": self.pixel_accuracy,
            "missing": self.n_missing,
            "aggregation": QUERY_MEAN,
            "frame_mean": self.frame_mean(),
        }

    def to_dict(self) -> dict:
        return {
            "summary": self.summary(),
            "per_category": self.per_category(),
            "frames": [dataclasses.asdict(f) for f in self.frames],
        }


MapsFor = Callable[[FrameLabels, str], Optional[np.ndarray]]
"""(frame, category) → its relevancy map (H×W or L×H×W), or None when it is missing (scored 0)."""


def as_levels(array: np.ndarray, frame: FrameLabels, category: str, single_level: bool = False) -> np.ndarray:
    """Check a map against the frame's label size and return it as float32 L×H×W."""
    array = np.asarray(array)
    if array.ndim == 2:
        array = array[None]
    expected = (frame.height, frame.width)
    if array.ndim != 3 or array.shape[1:] != expected or array.shape[0] < 1:
        raise SadgsError(
            f"frame {frame.name!r}, query {category!r}: map shape {tuple(np.asarray(array).shape)} does not match "
            f"the label size {frame.height}×{frame.width} (expected H×W or L×H×W)"
        )
    if single_level and array.shape[0] != 1:
        raise SadgsError(f"frame {frame.name!r}, query {category!r}: this protocol scores one level, got {array.shape[0]} levels")
    if not np.isfinite(array).all():
        raise SadgsError(f"frame {frame.name!r}, query {category!r}: the map holds NaN or infinite values")
    return array.astype(np.float32, copy=False)


def prefiltered(protocol: Protocol, levels: np.ndarray) -> np.ndarray:
    """Each level through the protocol's mean filter (30×30 filter2D or 29×29 average pool)."""
    prefilter = box_filter_30 if protocol.prefilter == "box30" else average_pool_29
    return np.stack([prefilter(rel) for rel in levels])


def segmentation_masks(protocol: Protocol, levels: np.ndarray, filtered: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per level: the blended map v = ½(filter(rel) + rel) and the smoothed binary mask (LangSplat §1.6)."""
    smooth = majority_smooth if protocol.majority == "smooth" else average_pool_majority
    blended = np.empty_like(levels)
    masks = np.empty(levels.shape, bool)
    for i, rel in enumerate(levels):
        v = np.float32(0.5) * (filtered[i] + rel)
        o = v - v.min()
        o = o / (o.max() + np.float32(1e-9))  # float32, as torch adds the 1e-9 (NumPy 1.x would promote)
        o = np.clip(o * 2.0 - 1.0, 0, 1)
        blended[i] = v
        masks[i] = smooth(o > protocol.threshold)
    return blended, masks


def choose_level(protocol: Protocol, blended: np.ndarray, masks: np.ndarray) -> int:
    """LangSplat: argmax_i max(v_i). LangSplatV2 3D-OVS: argmax over i ≥ 1 of mean(v_i inside mask_i), level 0
    scoring 0 and an empty mask scoring NaN (which wins argmax, as in the original)."""
    if protocol.level_rule == "max":
        return int(np.argmax(blended.reshape(len(blended), -1).max(axis=1)))
    scores = np.zeros(len(blended), np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        for i in range(1, len(blended)):
            scores[i] = (blended[i] * masks[i]).sum(dtype=np.float64) / masks[i].sum()
    return int(np.argmax(scores))


def localize(filtered: np.ndarray, bboxes: np.ndarray) -> tuple[bool, int]:
    """Hit if any pixel at the maximum of the filtered map (best level) lies in any box, borders included."""
    level = int(np.argmax(filtered.reshape(len(filtered), -1).max(axis=1)))
    ys, xs = np.nonzero(filtered[level] == filtered[level].max())
    boxes = np.asarray(bboxes, np.float64).reshape(-1, 4)
    x_min, x_max = np.minimum(boxes[:, 0], boxes[:, 2]), np.maximum(boxes[:, 0], boxes[:, 2])
    y_min, y_max = np.minimum(boxes[:, 1], boxes[:, 3]), np.maximum(boxes[:, 1], boxes[:, 3])
    inside = (
        (xs[:, None] >= x_min) & (xs[:, None] <= x_max) & (ys[:, None] >= y_min) & (ys[:, None] <= y_max)
    )
    return bool(inside.any()), level


def score_open_query(protocol: Protocol, levels: np.ndarray, label: CategoryLabel, category: str) -> QueryScore:
    filtered = prefiltered(protocol, levels)
    blended, masks = segmentation_masks(protocol, levels, filtered)
    level = choose_level(protocol, blended, masks)
    hit, loc_level = localize(filtered, label.bboxes) if protocol.localization else (None, None)
    return QueryScore(category, iou(label.mask, masks[level]), hit, level, loc_level, False)


def jaccard_per_class(gt: np.ndarray, pred: np.ndarray) -> np.ndarray:
    """sklearn `jaccard_score(gt, pred, average=None)` for (N, C) indicator arrays: tp / (tp + fp + fn), 0 if empty."""
    gt, pred = gt.astype(bool), pred.astype(bool)
    tp = (gt & pred).sum(axis=0)
    denominator = (gt | pred).sum(axis=0)
    return np.divide(tp, denominator, out=np.zeros(gt.shape[1], np.float64), where=denominator > 0)


def score_closed_frame(frame: FrameLabels, maps: dict[str, Optional[np.ndarray]]) -> FrameScore:
    """3D-OVS: every pixel takes the highest-scoring class (sorted order, first wins ties); missing maps never win."""
    classes = sorted(frame.categories)
    scores = np.full((len(classes), frame.height, frame.width), -np.inf, np.float32)
    for c, name in enumerate(classes):
        if maps[name] is not None:
            scores[c] = as_levels(maps[name], frame, name, single_level=True)[0]
    predicted = scores.argmax(axis=0).reshape(-1)
    onehot = np.zeros((predicted.size, len(classes)), bool)
    onehot[np.arange(predicted.size), predicted] = True
    gt = np.stack([frame.categories[name].mask.reshape(-1) for name in classes], axis=1)
    ious = jaccard_per_class(gt, onehot)
    accuracy = float((gt == onehot).all(axis=1).mean())
    queries = [QueryScore(name, float(ious[c]), None, 0, None, maps[name] is None) for c, name in enumerate(classes)]
    return FrameScore(frame.name, frame.index, queries, accuracy)


def score_frames(protocol: Protocol | str, frames: Iterable[FrameLabels], maps_for: MapsFor, progress: bool = True) -> ProtocolResult:
    """Score every labelled (frame, query) pair with `maps_for(frame, category)`; None maps score 0.

    The API `sadgs eval RUN` uses: `frames = read_protocol_labels(protocol, label_dir, render_size)`, then
    `maps_for` renders camera `frame.index` (cameras sorted by name) at `frame.height × frame.width` and
    returns the query's relevancy map (H×W float32). For `3d-ovs` it is called once per class, and the
    argmax over the returned maps is the prediction (3D-OVS argmaxes cos(feature, text)). Maps of the wrong
    size, with NaNs, or with several levels for a single-level protocol raise a one-line `SadgsError`."""
    from tqdm import tqdm

    protocol = get_protocol(protocol) if isinstance(protocol, str) else protocol
    frames = list(frames)
    scored: list[FrameScore] = []
    bar = tqdm(frames, desc=f"eval {protocol.name}", unit="frame", disable=not progress)
    for frame in bar:
        if protocol.closed_set:
            scored.append(score_closed_frame(frame, {name: maps_for(frame, name) for name in frame.categories}))
        else:
            queries = []
            for category, label in frame.categories.items():
                array = maps_for(frame, category)
                if array is None:
                    queries.append(QueryScore(category, 0.0, False if protocol.localization else None, -1, None, True))
                    continue
                levels = as_levels(array, frame, category, single_level=protocol.single_level)
                queries.append(score_open_query(protocol, levels, label, category))
            scored.append(FrameScore(frame.name, frame.index, queries))
        pairs = [q for f in scored for q in f.queries]
        bar.set_postfix(miou=f"{np.mean([q.iou for q in pairs]):.3f}" if pairs else "-")
    return ProtocolResult(protocol.name, scored)
