"""Descriptions as a VLM would give them: per track, short phrases from representative views, some wrong.

For each track: split the frames where its mask is present into `views_per_track` contiguous stretches of
the trajectory and take from each the frame where the object it carries is most visible (large,
spread-out views; measured on the exact ids, so leakage does not steer the choice). The phrase is drawn
from the pool of the object the track carries in that view (during an identity switch, the other
object); then exactly round(outlier_rate · n) of all descriptions, chosen at random, are replaced by an
outlier: a phrase of one of the two nearest objects, a background word, or one of the object's
wrong-attribute phrases.
"""

from __future__ import annotations

import numpy as np

from sadgs.synthetic.spec import SceneSpec
from sadgs.synthetic.tracker_noise import TrackerOutput


def object_centres(spec: SceneSpec) -> np.ndarray:
    """K×3 mean of each object's part centres (for 'nearest neighbour' outliers)."""
    return np.array([np.mean([p.center for p in obj.parts], axis=0) for obj in spec.objects])


def representative_views(areas: np.ndarray, count: int) -> list[int]:
    """Frames with the largest area in `count` contiguous stretches of the frames where area > 0."""
    present = np.flatnonzero(areas > 0)
    if present.size == 0:
        return []
    chunks = np.array_split(present, min(count, present.size))
    return [int(chunk[np.argmax(areas[chunk])]) for chunk in chunks]


def describe_tracks(
    spec: SceneSpec, tracker: TrackerOutput, gt_ids: list[np.ndarray], view_names: list[str], seed: int
) -> tuple[dict[int, list[dict[str, str]]], list[dict]]:
    """Descriptions file content (track id → [{view, text}]) and the truth behind each entry."""
    cfg = spec.descriptions
    rng_pool, rng_outlier = (np.random.default_rng(s) for s in np.random.SeedSequence([seed, 0xDE5C]).spawn(2))
    centres = object_centres(spec)
    n_objects = len(spec.objects)
    visible_area = np.stack([np.bincount(ids.ravel(), minlength=n_objects + 1)[1:] for ids in gt_ids])
    entries: list[dict] = []
    for track in tracker.tracks:
        frames, objects = np.nonzero(tracker.track_of == track.track_id)
        carried = np.zeros(len(gt_ids), dtype=np.int64)  # 1-based object carried in each frame, 0 = none
        carried[frames] = objects + 1
        present = np.array([(m == track.track_id).any() for m in tracker.masks])
        if frames.size == 0:  # a part track of a split object carries its object wherever it is present
            carried[present] = track.object_id
        areas = np.where(present & (carried > 0), visible_area[np.arange(len(gt_ids)), np.maximum(carried - 1, 0)], 0)
        for f in representative_views(areas, cfg.views_per_track):
            described = int(carried[f])
            pool = spec.objects[described - 1].phrases
            entries.append(
                {"track": track.track_id, "view": view_names[f], "object_id": described, "kind": "pool", "text": str(rng_pool.choice(pool))}
            )
    n_out = int(round(cfg.outlier_rate * len(entries))) if cfg.outlier_kinds else 0
    for i in sorted(int(i) for i in rng_outlier.choice(len(entries), size=n_out, replace=False)):
        entry = entries[i]
        kind = str(rng_outlier.choice(cfg.outlier_kinds))
        k = entry["object_id"] - 1
        if kind == "wrong_attribute" and not spec.objects[k].wrong_attribute:
            kind = "background"
        if kind == "neighbour":
            order = [j for j in np.argsort(np.linalg.norm(centres - centres[k], axis=1)) if j != k][:2]
            text = str(rng_outlier.choice(spec.objects[int(rng_outlier.choice(order))].phrases))
        elif kind == "background":
            text = str(rng_outlier.choice(cfg.background_words))
        else:
            text = str(rng_outlier.choice(spec.objects[k].wrong_attribute))
        entry["kind"], entry["text"] = kind, text
    descriptions: dict[int, list[dict[str, str]]] = {t.track_id: [] for t in tracker.tracks}
    for entry in entries:
        descriptions[entry["track"]].append({"view": entry["view"], "text": entry["text"]})
    return {t: d for t, d in descriptions.items() if d}, entries
