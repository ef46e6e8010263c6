"""The tracker failure modes the paper's GSFL targets (bleeding, cross-view inconsistency, merge, split): each
happens at the rate the spec asks for, does what it says to the masks, and leaves the other modes' streams alone."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from helpers.synth_fixtures import small_scene

from sadgs.priors.formats import read_track_mask
from sadgs.synthetic.spec import only_failures
from sadgs.synthetic.tracker_spec import FAILURE_MODES
from sadgs.synthetic.tracker_noise import simulate_tracker


@pytest.fixture(scope="module")
def truth(tmp_path_factory):
    spec, out = small_scene(tmp_path_factory)
    stems = sorted(p.stem for p in (out / "images").glob("*.png"))
    ids = [read_track_mask(out / "ground_truth" / "ids" / f"{s}.png").astype(np.int64) for s in stems]
    depth = [np.load(out / "ground_truth" / "depth" / f"{s}.npy") for s in stems]
    return spec, ids, depth


def only(spec, mode, **rates):
    spec = only_failures(spec, (mode,))
    section = "id_switch" if mode == "swap" else mode
    if rates:
        tracker = spec.tracker
        spec = dataclasses.replace(spec, tracker=dataclasses.replace(
            tracker, **{section: dataclasses.replace(getattr(tracker, section), **rates)}))
    return spec


def owner_of(out):
    lut = np.zeros(256, np.int64)
    for t in out.tracks:
        lut[t.track_id] = t.object_id
    return lut


def test_only_failures_switches_exactly_the_named_modes(truth):
    spec, _, _ = truth
    on = only_failures(spec, ("bleeding", "swap"))
    enabled = {m: getattr(on.tracker, "id_switch" if m == "swap" else m).enabled for m in FAILURE_MODES}
    assert enabled == {m: m in ("bleeding", "swap") for m in FAILURE_MODES}
    with pytest.raises(ValueError, match="unknown failure mode 'blur'"):
        only_failures(spec, ("blur",))


def test_without_any_failure_the_masks_are_the_truth_under_track_ids(truth):
    spec, ids, depth = truth
    out = simulate_tracker(only_failures(spec, ()), ids, 3, depth)
    lut = owner_of(out)
    assert all(np.array_equal(lut[m], g) for m, g in zip(out.masks, ids))
    assert all(r["wrong_foreground_px"] == 0 for r in out.frames)


@pytest.mark.parametrize("fraction", [0.25, 0.5])
def test_bleeding_spills_onto_what_lies_behind_in_its_share_of_the_frames(truth, fraction):
    spec, ids, depth = truth
    spec = only(spec, "bleeding", frame_fraction=fraction, band_px=(2, 4))
    out = simulate_tracker(spec, ids, 3, depth)
    frames = out.events["bleed_frames"]
    assert len(frames) == round(fraction * len(ids))
    lut = owner_of(out)
    for f, (mask, g, d) in enumerate(zip(out.masks, ids, depth)):
        given = lut[mask]
        changed = (given != g) | ((mask > 0) != (g > 0))
        if f not in frames:
            assert not changed.any() and out.frames[f]["bled_px"] == 0
            continue
        assert out.frames[f]["bled_px"] == int(changed.sum()) > 0
        assert out.frames[f]["bled_onto_background_px"] == int((changed & (g == 0)).sum())
        for k in np.unique(given[changed]):  # every spilled pixel lies behind the object it was given to, within the band
            from scipy import ndimage

            own = g == k
            dist, (r, c) = ndimage.distance_transform_edt(~own, return_indices=True)
            spilled = changed & (given == k)
            assert dist[spilled].max() <= 4 + 1e-9
            assert (d[spilled] >= d[r, c][spilled] + spec.tracker.bleeding.min_depth_step - 1e-6).mean() > 0.95


def test_inconsistency_gives_a_part_of_one_object_to_its_nearest_neighbour(truth):
    spec, ids, depth = truth
    spec = only(spec, "inconsistency", frame_fraction=0.5, part_fraction=(0.2, 0.4))
    out = simulate_tracker(spec, ids, 3, depth)
    events = out.events["inconsistencies"]
    assert len(events) == round(0.5 * len(ids))
    names = [o.name for o in spec.objects]
    lut = owner_of(out)
    for e in events:
        f, k, other = e["frame"], names.index(e["object"]) + 1, names.index(e["given_to"]) + 1
        own = ids[f] == k
        moved = own & (lut[out.masks[f]] == other)
        assert moved.sum() == e["px"] == out.frames[f]["inconsistent_px"]
        assert 0.2 - 0.01 <= e["px"] / own.sum() <= 0.4 + 0.01
        assert (lut[out.masks[f]][own & ~moved] == k).all()
    untouched = set(range(len(ids))) - {e["frame"] for e in events}
    assert all(np.array_equal(lut[out.masks[f]], ids[f]) for f in untouched)


def test_merge_puts_two_touching_objects_under_one_track(truth):
    spec, ids, depth = truth
    spec = only(spec, "merge", frame_fraction=0.5)
    out = simulate_tracker(spec, ids, 3, depth)
    eligible = out.events["merge_eligible_frames"]
    assert eligible > 0 and len(out.events["merges"]) == round(0.5 * eligible)
    names = [o.name for o in spec.objects]
    for e in out.events["merges"]:
        f = e["frame"]
        keep, lose = (names.index(n) + 1 for n in e["objects"])
        mask = out.masks[f]
        assert np.unique(mask[ids[f] == lose]).tolist() == np.unique(mask[ids[f] == keep]).tolist()
        assert (ids[f] == lose).sum() == e["px"] == out.frames[f]["wrong_foreground_px"]
        from scipy import ndimage

        assert (ndimage.binary_dilation(ids[f] == keep) & (ids[f] == lose)).any()  # they touch


def test_split_gives_one_part_track_per_object_and_its_pixels_stay_right(truth):
    spec, ids, depth = truth
    spec = only(spec, "split", frame_fraction=0.5, part_fraction=(0.3, 0.5))
    out = simulate_tracker(spec, ids, 3, depth)
    splits = out.events["splits"]
    assert len(splits) == round(0.5 * len(ids))
    names = [o.name for o in spec.objects]
    part = {}
    for e in splits:
        part.setdefault(e["object"], e["track"])
        assert part[e["object"]] == e["track"]  # the same part track every time
        f, k = e["frame"], names.index(e["object"]) + 1
        assert (out.masks[f] == e["track"]).sum() == e["px"]
        assert 0.3 - 0.01 <= e["px"] / (ids[f] == k).sum() <= 0.5 + 0.01
    assert {t.track_id: t.object_id for t in out.tracks if t.track_id in part.values()} == {
        part[n]: names.index(n) + 1 for n in part}
    assert all(r["wrong_foreground_px"] == 0 for r in out.frames)  # a part track belongs to the right object


def test_a_new_mode_leaves_the_others_unchanged(truth):
    spec, ids, depth = truth
    base = only_failures(spec, ("swap", "leakage", "missed"))
    both = only_failures(spec, ("swap", "leakage", "missed", "split"))
    a, b = simulate_tracker(base, ids, 3, depth), simulate_tracker(both, ids, 3, depth)
    assert a.events["switch_runs"] == b.events["switch_runs"] and a.events["leak_frames"] == b.events["leak_frames"]
    assert np.array_equal(a.track_of, b.track_of)


def test_bad_rates_are_one_line_spec_errors():
    from helpers.synth_fixtures import small_spec_dict

    from sadgs.synthetic.spec import spec_from_dict

    with pytest.raises(ValueError, match=r"tracker.bleeding.frame_fraction: 1.5 is not in \[0, 1\]"):
        spec_from_dict(small_spec_dict(tracker__bleeding={"enabled": True, "frame_fraction": 1.5}))
    with pytest.raises(ValueError, match="tracker.split.part_fraction: need 0 < low <= high < 1"):
        spec_from_dict(small_spec_dict(tracker__split={"enabled": True, "part_fraction": [0.5, 1.0]}))
    with pytest.raises(ValueError, match="tracker.bleeding.band_px: need 1 <= low <= high"):
        spec_from_dict(small_spec_dict(tracker__bleeding={"band_px": [0, 3]}))
