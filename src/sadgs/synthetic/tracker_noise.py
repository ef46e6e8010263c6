"""Tracker masks as SAM + DEVA would give them: exact instance ids turned into noisy track ids.

Failure modes, applied in this order, each with its own random stream (switching one off leaves the
others unchanged):
1. track ids are a random permutation of 1..255 (DEVA's short ids), not the ground-truth ids;
2. re-entry: one object gets a new track id when it becomes visible again after leaving the view;
3. identity switches: each listed pair of objects swaps track ids over one contiguous run of frames;
4. over-segmentation (split): in a fraction of the frames one object's far side (a straight cut) gets a
   part track of its own;
5. under-segmentation (merge): in a fraction of the frames where objects touch, one touching pair shares
   the first object's track;
6. cross-view inconsistency: in a fraction of the frames a part of one object takes the track of the
   nearest other object;
7. boundary bleeding across depth edges: in a fraction of the frames every mask spills a band of pixels
   onto what lies behind it (true depth farther by at least a step): the object or table behind;
8. boundary leakage: in a fraction of the frames every mask grows a few pixels into its neighbours;
9. missed detections: a fraction of the (frame, track) instances is dropped to background;
10. spurious fragments: small discs with a visible track's id on ground-truth background.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from sadgs.synthetic.mask_noise import bleed, disc, far_side, leak, touching_pairs
from sadgs.synthetic.spec import SceneSpec


class SpecError(ValueError):
    """The spec asks for something this scene cannot give (reported against the spec file)."""


@dataclass
class Track:
    track_id: int
    object_id: int
    """Ground-truth object the track follows (outside identity-switch runs)."""
    first_frame: int
    last_frame: int


@dataclass
class TrackerOutput:
    masks: list[np.ndarray]
    """Per frame, H×W uint8 track ids (0 = background)."""
    track_of: np.ndarray
    """frames × objects: the track id each object carries in each frame (after re-entry and switches,
    before leakage, misses and fragments)."""
    tracks: list[Track]
    frames: list[dict] = field(default_factory=list)
    """Per-frame noise record (see `noise_report`)."""
    events: dict = field(default_factory=dict)
    """Frame-level choices: leak frames, switch runs, the re-entry, dropped instances."""


def _reentry(spec: SceneSpec, visible: np.ndarray) -> tuple[int, int] | None:
    """(object index, first frame after its return) for the re-entry failure, or None when disabled."""
    cfg = spec.tracker.reentry
    if not cfg.enabled:
        return None
    names = [o.name for o in spec.objects]
    candidates = range(len(names)) if cfg.object == "auto" else [names.index(cfg.object)]
    for k in candidates:
        seen = np.flatnonzero(visible[:, k])
        if seen.size == 0:
            continue
        returns = [f for f in range(seen[0] + 1, len(visible)) if visible[f, k] and not visible[f - 1, k]]
        if returns:
            return k, returns[0]
    which = "no object" if cfg.object == "auto" else f"object {cfg.object!r}"
    raise SpecError(f"tracker.reentry: {which} never leaves the view and comes back along this orbit (pick another object or set enabled: false)")


def _switch_runs(spec: SceneSpec, visible: np.ndarray, rng: np.random.Generator) -> list[dict]:
    cfg = spec.tracker.id_switch
    n = len(visible)
    if not cfg.enabled or cfg.run_fraction <= 0:
        return []
    length = max(1, int(round(cfg.run_fraction * n)))
    names = [o.name for o in spec.objects]
    runs = []
    for a_name, b_name in cfg.pairs:
        a, b = names.index(a_name), names.index(b_name)
        both = visible[:, a] & visible[:, b]
        starts = [s for s in range(n - length + 1) if both[s : s + length].all()]
        start = int(rng.choice(starts)) if starts else int(rng.integers(0, n - length + 1))
        runs.append({"objects": [a_name, b_name], "first_frame": start, "last_frame": start + length - 1, "a": a, "b": b})
    return runs


def _chosen_frames(rng: np.random.Generator, eligible: list[int], fraction: float, enabled: bool) -> list[int]:
    """Exactly round(fraction · len(eligible)) of the eligible frames, at random, sorted."""
    n = int(round(fraction * len(eligible))) if enabled else 0
    return sorted(int(eligible[i]) for i in rng.choice(len(eligible), size=n, replace=False)) if n else []


def _assign_tracks(
    n_frames: int, n_objects: int, reentry: tuple[int, int] | None, rng: np.random.Generator
) -> tuple[np.ndarray, dict[int, int], np.ndarray]:
    """Random track ids in 1..255, one per object and one more for the re-entering object from its return on:
    track_of (frames × objects), the 1-based object of each id, and the drawn ids (the re-entry's last)."""
    pool = rng.choice(np.arange(1, 256), size=n_objects + (reentry is not None), replace=False)
    track_of = np.tile(pool[:n_objects], (n_frames, 1))  # track_of[f, k]: track id of object k in frame f
    owner = {int(pool[k]): k + 1 for k in range(n_objects)}
    if reentry is not None:
        k, frame = reentry
        track_of[frame:, k] = pool[n_objects]
        owner[int(pool[n_objects])] = k + 1
    return track_of, owner, pool


def _apply_switches(spec: SceneSpec, visible: np.ndarray, track_of: np.ndarray, rng: np.random.Generator) -> list[dict]:
    """Identity switches, in place: each listed pair swaps track ids over its run (`_switch_runs`). Returns the runs."""
    runs = _switch_runs(spec, visible, rng)
    for run in runs:
        sl = slice(run["first_frame"], run["last_frame"] + 1)
        a, b = run["a"], run["b"]
        track_of[sl, a], track_of[sl, b] = track_of[sl, b].copy(), track_of[sl, a].copy()
    return runs


def _apply_splits(
    spec: SceneSpec,
    masks: list[np.ndarray],
    gt_ids: list[np.ndarray],
    visible: np.ndarray,
    track_of: np.ndarray,
    owner: dict[int, int],
    rng: np.random.Generator,
) -> tuple[np.ndarray, list[dict]]:
    """Over-segmentation, in place: in the chosen frames one visible object's far side takes the object's part
    track (a free id, drawn the first time the object is split and added to `owner`). Returns the pixels split
    per frame and the splits."""
    cfg = spec.tracker.split
    n_frames, n_objects = len(masks), len(spec.objects)
    split_px = np.zeros(n_frames, dtype=np.int64)
    splits: list[dict] = []
    part_track: dict[int, int] = {}
    for f in _chosen_frames(rng, list(range(n_frames)), cfg.frame_fraction, cfg.enabled):
        objects = [k for k in range(n_objects) if visible[f, k]]
        if not objects:
            continue
        k = int(rng.choice(objects))
        if k not in part_track:
            free = np.setdiff1d(np.arange(1, 256), np.array(sorted(owner) + sorted(part_track.values())))
            part_track[k] = int(rng.choice(free))
            owner[part_track[k]] = k + 1
        part = far_side((masks[f] == track_of[f, k]) & (gt_ids[f] == k + 1), rng, cfg.part_fraction)
        masks[f][part] = part_track[k]
        split_px[f] = int(part.sum())
        splits.append({"frame": f, "object": spec.objects[k].name, "track": part_track[k], "px": split_px[f].item()})
    return split_px, splits


def _apply_merges(
    spec: SceneSpec, masks: list[np.ndarray], gt_ids: list[np.ndarray], visible: np.ndarray, track_of: np.ndarray, rng: np.random.Generator
) -> tuple[np.ndarray, list[dict], list[int], int]:
    """Under-segmentation, in place: in the chosen frames where visible objects touch, one touching pair, at
    random, takes the track of one of the two (a coin flip). Returns the pixels merged per frame, the merges,
    the merge frames and the number of frames where visible objects touch."""
    cfg = spec.tracker.merge
    n_frames = len(masks)
    merged_px = np.zeros(n_frames, dtype=np.int64)
    merges: list[dict] = []
    touching = {f: [(a, b) for a, b in touching_pairs(gt_ids[f]) if visible[f, a - 1] and visible[f, b - 1]] for f in range(n_frames)}
    merge_frames = _chosen_frames(rng, [f for f in range(n_frames) if touching[f]], cfg.frame_fraction, cfg.enabled)
    for f in merge_frames:
        pair = touching[f][int(rng.integers(len(touching[f])))]
        keep, lose = (pair[0] - 1, pair[1] - 1) if rng.random() < 0.5 else (pair[1] - 1, pair[0] - 1)
        taken = masks[f] == track_of[f, lose]
        masks[f][taken] = track_of[f, keep]
        merged_px[f] = int(taken.sum())
        merges.append({"frame": f, "objects": [spec.objects[keep].name, spec.objects[lose].name], "px": merged_px[f].item()})
    return merged_px, merges, merge_frames, sum(1 for f in range(n_frames) if touching[f])


def _apply_inconsistencies(
    spec: SceneSpec, masks: list[np.ndarray], gt_ids: list[np.ndarray], visible: np.ndarray, track_of: np.ndarray, rng: np.random.Generator
) -> tuple[np.ndarray, list[dict]]:
    """Cross-view inconsistency, in place: in the chosen frames the far side of one visible object takes the
    track of the nearest other visible object. Returns the pixels given away per frame and the inconsistencies."""
    inc = spec.tracker.inconsistency
    n_frames, n_objects = len(masks), len(spec.objects)
    inconsistent_px = np.zeros(n_frames, dtype=np.int64)
    inconsistencies: list[dict] = []
    for f in _chosen_frames(rng, list(range(n_frames)), inc.frame_fraction, inc.enabled):
        objects = [k for k in range(n_objects) if visible[f, k]]
        if len(objects) < 2:
            continue
        k = int(rng.choice(objects))
        dist = ndimage.distance_transform_edt(gt_ids[f] != k + 1)
        other = min((j for j in objects if j != k), key=lambda j: (float(dist[gt_ids[f] == j + 1].min()), j))
        part = far_side((masks[f] == track_of[f, k]) & (gt_ids[f] == k + 1), rng, inc.part_fraction)
        masks[f][part] = track_of[f, other]
        inconsistent_px[f] = int(part.sum())
        inconsistencies.append({"frame": f, "object": spec.objects[k].name, "given_to": spec.objects[other].name,
                                "px": inconsistent_px[f].item()})
    return inconsistent_px, inconsistencies


def _apply_bleeding(
    spec: SceneSpec, masks: list[np.ndarray], gt_ids: list[np.ndarray], gt_depth: list[np.ndarray] | None, rng: np.random.Generator
) -> tuple[list[int], np.ndarray, np.ndarray]:
    """Boundary bleeding across depth edges, in place, in the chosen frames (`bleed`). Returns the bleed frames
    and the pixels bled per frame, all and onto ground-truth background."""
    bl = spec.tracker.bleeding
    n_frames = len(masks)
    bled_px = np.zeros(n_frames, dtype=np.int64)
    bled_onto_background_px = np.zeros(n_frames, dtype=np.int64)
    bleed_frames = _chosen_frames(rng, list(range(n_frames)), bl.frame_fraction, bl.enabled)
    if bleed_frames and gt_depth is None:
        raise ValueError("tracker bleeding needs the true depth of every frame")
    for f in bleed_frames:
        changed = bleed(masks[f], gt_depth[f], rng, bl.band_px, bl.min_depth_step)
        bled_px[f] = int(changed.sum())
        bled_onto_background_px[f] = int((changed & (gt_ids[f] == 0)).sum())
    return bleed_frames, bled_px, bled_onto_background_px


def _apply_leakage(spec: SceneSpec, masks: list[np.ndarray], rng: np.random.Generator) -> tuple[list[int], np.ndarray]:
    """Boundary leakage, in place, in the chosen frames (`leak`). Returns the leak frames and the pixels leaked per frame."""
    leak_cfg = spec.tracker.leakage
    n_frames = len(masks)
    n_leak = int(round(leak_cfg.frame_fraction * n_frames)) if leak_cfg.enabled else 0
    leak_frames = sorted(int(f) for f in rng.choice(n_frames, size=n_leak, replace=False))
    leaked = np.zeros(n_frames, dtype=np.int64)
    for f in leak_frames:
        leaked[f] = leak(masks[f], rng, leak_cfg.grow_px)
    return leak_frames, leaked


def _apply_misses(spec: SceneSpec, masks: list[np.ndarray], rng: np.random.Generator) -> tuple[int, list[tuple[int, int]]]:
    """Missed detections, in place: a share of the (frame, track) instances drops to background. Returns the
    number of instances and the dropped ones, sorted."""
    cfg = spec.tracker
    instances = [(f, int(t)) for f, m in enumerate(masks) for t, c in zip(*np.unique(m, return_counts=True)) if t != 0 and c >= cfg.min_instance_px]
    n_drop = int(round(cfg.missed.rate * len(instances))) if cfg.missed.enabled else 0
    dropped = sorted(instances[i] for i in rng.choice(len(instances), size=n_drop, replace=False))
    for f, t in dropped:
        masks[f][masks[f] == t] = 0
    return len(instances), dropped


def _apply_spurious(spec: SceneSpec, masks: list[np.ndarray], gt_ids: list[np.ndarray], rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Spurious fragments, in place: a Poisson number of discs per frame with a visible track's id, on pixels that
    are background in the truth and the mask. Returns the blobs and their pixels per frame."""
    sp = spec.tracker.spurious
    n_frames = len(masks)
    spurious_px = np.zeros(n_frames, dtype=np.int64)
    spurious_blobs = np.zeros(n_frames, dtype=np.int64)
    for f in range(n_frames):
        n_blobs = int(rng.poisson(sp.blobs_per_frame)) if sp.enabled else 0
        background = np.flatnonzero(gt_ids[f].ravel() == 0)
        for _ in range(n_blobs):
            present = [int(t) for t in np.unique(masks[f]) if t != 0]
            radius = int(rng.integers(sp.radius_px[0], sp.radius_px[1] + 1))
            centre = int(rng.choice(background)) if background.size else -1
            track = int(rng.choice(present)) if present else 0
            if centre < 0 or track == 0:
                continue
            blob = disc(masks[f].shape, *divmod(centre, masks[f].shape[1]), radius) & (gt_ids[f] == 0) & (masks[f] == 0)
            masks[f][blob] = track
            spurious_px[f] += int(blob.sum())
            spurious_blobs[f] += 1
    return spurious_blobs, spurious_px


def _frame_reports(
    gt_ids: list[np.ndarray],
    masks: list[np.ndarray],
    track_of: np.ndarray,
    visible: np.ndarray,
    owner: dict[int, int],
    counts: dict[str, np.ndarray],
    leak_frames: list[int],
    bleed_frames: list[int],
    dropped: list[tuple[int, int]],
) -> list[dict]:
    """The per-frame noise record: what each failure mode did (`counts`: per-frame counts under their report
    names) and how much of the foreground ends up under a track of another object."""
    n_objects = track_of.shape[1]
    owner_lut = np.zeros(256, dtype=np.int64)
    for t, k in owner.items():
        owner_lut[t] = k
    dropped_by_frame: dict[int, list[int]] = {}
    for f, t in dropped:
        dropped_by_frame.setdefault(f, []).append(t)
    frames = []
    for f, (ids, mask) in enumerate(zip(gt_ids, masks)):
        fg = ids > 0
        wrong = fg & (owner_lut[mask] != ids)
        switched = [int(track_of[f, k]) for k in range(n_objects) if visible[f, k] and owner[int(track_of[f, k])] != k + 1]
        frames.append(
            {
                "frame": f,
                "leakage": f in leak_frames,
                "leaked_px": int(counts["leaked_px"][f]),
                "split_px": int(counts["split_px"][f]),
                "merged_px": int(counts["merged_px"][f]),
                "inconsistent_px": int(counts["inconsistent_px"][f]),
                "bleeding": f in bleed_frames,
                "bled_px": int(counts["bled_px"][f]),
                "bled_onto_background_px": int(counts["bled_onto_background_px"][f]),
                "switched_instances": len(switched),
                "switched_tracks": switched,
                "dropped_instances": len(dropped_by_frame.get(f, [])),
                "dropped_tracks": dropped_by_frame.get(f, []),
                "spurious_blobs": int(counts["spurious_blobs"][f]),
                "spurious_px": int(counts["spurious_px"][f]),
                "foreground_px": int(fg.sum()),
                "wrong_foreground_px": int(wrong.sum()),
                "wrong_foreground_fraction": float(wrong.sum() / max(1, fg.sum())),
            }
        )
    return frames


def simulate_tracker(spec: SceneSpec, gt_ids: list[np.ndarray], seed: int, gt_depth: list[np.ndarray] | None = None) -> TrackerOutput:
    """Turn exact per-frame object ids (0 = background, 1..K) into noisy 8-bit tracker masks; bleeding needs the
    true per-frame depth `gt_depth` (inf where a ray sees the sky)."""
    n_frames, n_objects = len(gt_ids), len(spec.objects)
    streams = [np.random.default_rng(s) for s in np.random.SeedSequence([seed, 0x7AC4]).spawn(9)]
    rng_ids, rng_switch, rng_leak, rng_miss, rng_spur, rng_split, rng_merge, rng_incons, rng_bleed = streams

    area = np.stack([np.bincount(ids.ravel(), minlength=n_objects + 1)[1:] for ids in gt_ids])
    visible = area >= max(1, spec.tracker.min_instance_px)
    reentry = _reentry(spec, visible)
    track_of, owner, pool = _assign_tracks(n_frames, n_objects, reentry, rng_ids)
    runs = _apply_switches(spec, visible, track_of, rng_switch)
    masks = [np.concatenate([[0], track_of[f]]).astype(np.uint8)[ids] for f, ids in enumerate(gt_ids)]

    counts: dict[str, np.ndarray] = {}  # per-frame counts of each failure mode, under their report names
    counts["split_px"], splits = _apply_splits(spec, masks, gt_ids, visible, track_of, owner, rng_split)
    counts["merged_px"], merges, merge_frames, merge_eligible = _apply_merges(spec, masks, gt_ids, visible, track_of, rng_merge)
    counts["inconsistent_px"], inconsistencies = _apply_inconsistencies(spec, masks, gt_ids, visible, track_of, rng_incons)
    bleed_frames, counts["bled_px"], counts["bled_onto_background_px"] = _apply_bleeding(spec, masks, gt_ids, gt_depth, rng_bleed)
    leak_frames, counts["leaked_px"] = _apply_leakage(spec, masks, rng_leak)
    n_instances, dropped = _apply_misses(spec, masks, rng_miss)
    counts["spurious_blobs"], counts["spurious_px"] = _apply_spurious(spec, masks, gt_ids, rng_spur)

    frames = _frame_reports(gt_ids, masks, track_of, visible, owner, counts, leak_frames, bleed_frames, dropped)
    tracks = []
    for t, k in sorted(owner.items()):
        in_frames = [f for f in range(n_frames) if (masks[f] == t).any()]
        tracks.append(Track(t, k, min(in_frames, default=-1), max(in_frames, default=-1)))
    events = {
        "leak_frames": leak_frames,
        "switch_runs": [{key: v for key, v in r.items() if key not in ("a", "b")} for r in runs],
        "reentry": None
        if reentry is None
        else {"object": spec.objects[reentry[0]].name, "frame": reentry[1], "old_track": int(pool[reentry[0]]), "new_track": int(pool[n_objects])},
        "instances": n_instances,
        "dropped": [[f, t] for f, t in dropped],
        "splits": splits,
        "merge_frames": merge_frames,
        "merge_eligible_frames": merge_eligible,
        "merges": merges,
        "inconsistencies": inconsistencies,
        "bleed_frames": bleed_frames,
    }
    return TrackerOutput(masks, track_of, tracks, frames, events)
