"""Tracker and description noise: each rate is what the spec asks for, re-derived from the written files."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy import ndimage
from helpers.synth_fixtures import small_scene, small_spec

from sadgs.priors.formats import read_descriptions, read_track_mask
from sadgs.synthetic.tracker_noise import simulate_tracker


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    spec, out = small_scene(tmp_path_factory)
    stems = sorted(p.stem for p in (out / "images").glob("*.png"))
    gt = [read_track_mask(out / "ground_truth" / "ids" / f"{s}.png") for s in stems]
    masks = [read_track_mask(out / "object_mask" / f"{s}.png") for s in stems]
    tracks = json.loads((out / "ground_truth" / "tracks.json").read_text())
    report = json.loads((out / "noise_report.json").read_text())
    return spec, out, stems, gt, masks, tracks, report


def expected_tracks(spec, tracks, events, n_frames):
    """expected[f, k]: the track id that object k should carry in frame f, from tracks.json and the events."""
    names = [o.name for o in spec.objects]
    first = {o["object_id"]: o["tracks"] for o in tracks["objects"]}
    expected = np.array([[first[k + 1][0] for k in range(len(names))] for _ in range(n_frames)])
    if events["reentry"]:
        r = events["reentry"]
        k = names.index(r["object"])
        assert first[k + 1] == [r["old_track"], r["new_track"]]  # in order of appearance
        expected[r["frame"] :, k] = r["new_track"]
    for run in events["switch_runs"]:
        a, b = (names.index(n) for n in run["objects"])
        sl = slice(run["first_frame"], run["last_frame"] + 1)
        expected[sl, a], expected[sl, b] = expected[sl, b].copy(), expected[sl, a].copy()
    return expected


def test_masks_are_8bit_and_track_ids_are_not_the_gt_ids(scene):
    spec, out, stems, gt, masks, tracks, report = scene
    from PIL import Image

    with Image.open(out / "object_mask" / f"{stems[0]}.png") as img:
        assert img.mode == "L"
    owner = {int(t): v["object_id"] for t, v in tracks["tracks"].items()}
    assert any(t != k for t, k in owner.items())
    assert len(set(owner)) == len(owner) and all(1 <= t <= 255 for t in owner)


def test_identity_switch_runs(scene):
    spec, out, stems, gt, masks, tracks, report = scene
    n = len(stems)
    runs = report["events"]["switch_runs"]
    assert [r["objects"] for r in runs] == [list(p) for p in spec.tracker.id_switch.pairs]
    names = [o.name for o in spec.objects]
    first = {o["object_id"]: o["tracks"][0] for o in tracks["objects"]}
    for run in runs:
        assert run["last_frame"] - run["first_frame"] + 1 == round(spec.tracker.id_switch.run_fraction * n)
        a, b = (names.index(x) + 1 for x in run["objects"])
        clean = [f for f in range(run["first_frame"], run["last_frame"] + 1) if f not in report["events"]["leak_frames"]]
        assert clean
        for f in clean:  # outside leak frames, object a carries exactly b's track (or 0 where dropped)
            ids = masks[f][gt[f] == a]
            assert set(np.unique(ids[ids > 0]).tolist()) <= {first[b]}


def test_reentry_gives_a_new_track_after_the_object_returns(scene):
    spec, out, stems, gt, masks, tracks, report = scene
    r = report["events"]["reentry"]
    assert r["object"] == spec.tracker.reentry.object
    k = [o.name for o in spec.objects].index(r["object"]) + 1
    visible = np.array([(g == k).any() for g in gt])
    assert not visible[r["frame"] - 1] and visible[r["frame"]] and visible[: r["frame"]].any()
    assert all(not (m == r["new_track"]).any() for m in masks[: r["frame"]])
    assert all(not (m == r["old_track"]).any() for m in masks[r["frame"] :])
    assert tracks["tracks"][str(r["new_track"])]["object_id"] == k == tracks["tracks"][str(r["old_track"])]["object_id"]


def test_leakage_missed_and_spurious_rates_from_the_files(scene):
    spec, out, stems, gt, masks, tracks, report = scene
    n = len(stems)
    expected = expected_tracks(spec, tracks, report["events"], n)
    grow_max = spec.tracker.leakage.grow_px[1]
    leak_frames, missing, n_expected, spurious_px = [], 0, 0, 0
    for f in range(n):
        lut = np.concatenate([[0], expected[f]])
        want = lut[gt[f]]
        fg = gt[f] > 0
        foreign = fg & (masks[f] != 0) & (masks[f] != want)
        if foreign.any():
            leak_frames.append(f)
            for t in np.unique(masks[f][foreign]):
                source = np.isin(gt[f], np.flatnonzero(lut == t))  # the object that carries track t here
                dist = ndimage.distance_transform_edt(~source)
                assert dist[foreign & (masks[f] == t)].max() <= grow_max + 1e-9
        present = set(np.unique(masks[f][fg]).tolist())
        visible = [int(expected[f, k - 1]) for k in np.unique(gt[f]) if k > 0]
        n_expected += len(visible)
        missing += sum(1 for t in visible if t not in present)
        spurious_px += int((masks[f][~fg] > 0).sum())
    assert leak_frames == report["events"]["leak_frames"]
    assert len(leak_frames) == round(spec.tracker.leakage.frame_fraction * n)
    rate = spec.tracker.missed.rate
    assert missing == report["totals"]["dropped_instances"]
    assert abs(missing - rate * n_expected) <= 3 * np.sqrt(n_expected * rate * (1 - rate)) + 1
    assert spurious_px == report["totals"]["spurious_px"] > 0
    lam = spec.tracker.spurious.blobs_per_frame * n
    assert abs(report["totals"]["spurious_blobs"] - lam) <= 3 * np.sqrt(lam) + 1


def test_wrong_foreground_fraction_matches_a_recount(scene):
    spec, out, stems, gt, masks, tracks, report = scene
    owner = np.zeros(256, dtype=np.int64)
    for t, v in tracks["tracks"].items():
        owner[int(t)] = v["object_id"]
    wrong = sum(int(((g > 0) & (owner[m] != g)).sum()) for g, m in zip(gt, masks))
    fg = sum(int((g > 0).sum()) for g in gt)
    assert report["totals"]["wrong_foreground_px"] == wrong
    assert report["totals"]["wrong_foreground_fraction"] == pytest.approx(wrong / fg)
    assert 0.0 < wrong / fg < 0.5


@pytest.mark.parametrize("leak, missed, blobs", [(0.5, 0.2, 2.0), (0.1, 0.0, 0.0)])
def test_rates_follow_the_spec(scene, leak, missed, blobs):
    _, out, stems, gt, *_ = scene
    spec = small_spec(tracker__leakage__frame_fraction=leak, tracker__missed__rate=missed, tracker__spurious__blobs_per_frame=blobs)
    result = simulate_tracker(spec, gt, seed=11)
    n = len(gt)
    assert len(result.events["leak_frames"]) == round(leak * n)
    assert len(result.events["dropped"]) == round(missed * result.events["instances"])
    total_blobs = sum(r["spurious_blobs"] for r in result.frames)
    assert abs(total_blobs - blobs * n) <= 3 * np.sqrt(blobs * n) + 1


def test_all_noise_off_gives_exact_masks(scene):
    _, out, stems, gt, *_ = scene
    off = {f"tracker__{k}__enabled": False for k in ("leakage", "id_switch", "reentry", "missed", "spurious")}
    spec = small_spec(**off)
    result = simulate_tracker(spec, gt, seed=3)
    owner = np.zeros(256, dtype=np.int64)
    for t in result.tracks:
        owner[t.track_id] = t.object_id
    for g, m in zip(gt, result.masks):
        assert (owner[m] == g).all()
    assert all(r["wrong_foreground_px"] == 0 for r in result.frames)


def test_descriptions_views_pools_and_outlier_rate(scene):
    spec, out, stems, gt, masks, tracks, report = scene
    descriptions = read_descriptions(out / "descriptions.json")
    assert set(descriptions) <= {int(t) for t in tracks["tracks"]}
    names = [f"{s}.png" for s in stems]
    for track, entries in descriptions.items():
        assert 1 <= len(entries) <= spec.descriptions.views_per_track
        frames = [names.index(e["view"]) for e in entries]
        assert frames == sorted(frames) and len(set(frames)) == len(frames)  # spread along the trajectory
        assert all((masks[f] == track).any() for f in frames)
    truth = report["descriptions"]["truth"]
    assert len(truth) == sum(len(v) for v in descriptions.values())
    n_out = sum(1 for e in truth if e["kind"] != "pool")
    assert n_out == round(spec.descriptions.outlier_rate * len(truth))
    for e in truth:
        if e["kind"] == "pool":
            pool = spec.objects[e["object_id"] - 1].phrases
            assert e["text"] in pool
        elif e["kind"] == "background":
            assert e["text"] in spec.descriptions.background_words
        elif e["kind"] == "wrong_attribute":
            assert e["text"] in spec.objects[e["object_id"] - 1].wrong_attribute
        else:  # a neighbour's name
            others = {p for j, o in enumerate(spec.objects) if j != e["object_id"] - 1 for p in o.phrases}
            assert e["text"] in others
