"""Write a synthetic scene in the real on-disk formats, so it goes through the same loaders as a capture.

    DIR/images/frame_00001.png ...            RGB, trajectory order = sorted order
    DIR/sparse/0/{cameras,images,points3D}.txt  COLMAP text model (PINHOLE), SfM-like sparse points
    DIR/object_mask/<stem>.png                8-bit tracker masks (Gaussian Grouping layout), noisy
    DIR/descriptions.json                     sadgs descriptions file (per track: [{view, text}]), noisy
    DIR/label/<scene>/frame_XXXXX.{json,jpg}  LERF-OVS labels for every view (category = query name)
    DIR/ground_truth/ids/<stem>.png           16-bit exact object ids (0 = table / sky)
    DIR/ground_truth/depth/<stem>.npy         float32 z-depth in metres, inf where a ray sees the sky
    DIR/ground_truth/tracks.json              track id → object id, name and query
    DIR/noise_report.{json,md}                what the noise did, per frame and in total
    DIR/preview.png                           a few views: image, exact ids, tracker ids
    DIR/synth.json                            written last: spec, seed, counts (marks the scene complete)

Everything is written into a hidden sibling folder that is renamed onto DIR at the end, so a crashed run
never leaves a folder that looks complete.
"""

from __future__ import annotations

import shutil
import time
from pathlib import Path

import numpy as np
from PIL import Image

from sadgs.errors import input_error
from sadgs.evaluation.labels import label_object, write_lerf_label
from sadgs.io import write_json, write_text
from sadgs.priors.formats import write_descriptions, write_track_mask
from sadgs.scene.colmap_text import write_colmap_text
from sadgs.synthetic.contours import mask_polygon_and_bbox, upscale_mask
from sadgs.synthetic.describe import describe_tracks
from sadgs.synthetic.geometry import build_primitives
from sadgs.synthetic.sparse import sample_sparse_points
from sadgs.synthetic.spec import DEFAULT_SPEC, SceneSpec, spec_to_dict
from sadgs.synthetic.tracker_noise import SpecError, TrackerOutput, simulate_tracker
from sadgs.synthetic.views import orbit_cameras, render_view

SYNTH_FORMAT = "sadgs-synth/1"
MARKER = "synth.json"


def _check_target(out: Path, overwrite: bool) -> None:
    if out.exists() and not out.is_dir():
        raise input_error(out, "exists and is not a folder", "choose another --out")
    if out.is_dir() and any(out.iterdir()):
        if not (out / MARKER).is_file():
            raise input_error(out, "exists, is not empty and is not a generated scene", "choose another --out or empty it")
        if not overwrite:
            raise input_error(out, "already holds a generated scene", "pass --overwrite to replace it")


def _palette(n: int) -> np.ndarray:
    """Distinct colours for id visualisations (0 = black)."""
    rng = np.random.default_rng(12345)
    colours = rng.integers(40, 256, size=(n, 3)).astype(np.uint8)
    colours[0] = 0
    return colours


def _write_preview(path: Path, images: list[np.ndarray], gt_ids: list[np.ndarray], masks: list[np.ndarray]) -> None:
    picks = np.linspace(0, len(images) - 1, num=min(4, len(images))).round().astype(int)
    palette = _palette(65536)
    rows = [np.concatenate([images[i], palette[gt_ids[i] * 97 % 65536], palette[masks[i].astype(np.int64) * 131 % 65536]], axis=1) for i in picks]
    Image.fromarray(np.concatenate(rows, axis=0)).save(path)


def _noise_summary(spec: SceneSpec, tracker: TrackerOutput, view_names: list[str], entries: list[dict]) -> dict:
    frames = [{"view": view_names[r["frame"]], **r} for r in tracker.frames]
    keys = ["leaked_px", "switched_instances", "dropped_instances", "spurious_blobs", "spurious_px", "split_px", "merged_px",
            "inconsistent_px", "bled_px", "bled_onto_background_px", "foreground_px", "wrong_foreground_px"]
    totals = {k: int(sum(r[k] for r in frames)) for k in keys}
    totals["frames"] = len(frames)
    totals["leak_frames"] = len(tracker.events["leak_frames"])
    totals["bleed_frames"] = len(tracker.events["bleed_frames"])
    totals["split_frames"] = len(tracker.events["splits"])
    totals["merge_frames"] = len(tracker.events["merge_frames"])
    totals["merge_eligible_frames"] = tracker.events["merge_eligible_frames"]
    totals["inconsistent_frames"] = len(tracker.events["inconsistencies"])
    totals["instances"] = tracker.events["instances"]
    totals["wrong_foreground_fraction"] = totals["wrong_foreground_px"] / max(1, totals["foreground_px"])
    kinds = [e["kind"] for e in entries]
    by_kind = {k: kinds.count(k) for k in ("pool", "neighbour", "background", "wrong_attribute")}
    owner = {t.track_id: t.object_id for t in tracker.tracks}
    descriptions = {
        "entries": len(entries),
        "outliers": len(entries) - by_kind["pool"],
        "outlier_fraction": (len(entries) - by_kind["pool"]) / max(1, len(entries)),
        "by_kind": by_kind,
        "describes_other_object": sum(1 for e in entries if e["kind"] == "pool" and e["object_id"] != owner[e["track"]]),
        "truth": [{k: e[k] for k in ("track", "view", "text", "kind", "object_id")} for e in entries],
    }
    return {"format": "sadgs-synth-noise/1", "totals": totals, "events": tracker.events, "descriptions": descriptions, "frames": frames}


def _noise_markdown(report: dict, seed: int) -> str:
    t, d, ev = report["totals"], report["descriptions"], report["events"]
    lines = [
        f"# Noise report (seed {seed})",
        "",
        "| what | value |",
        "|---|---|",
        f"| frames with boundary leakage | {t['leak_frames']} of {t['frames']} |",
        f"| leaked pixels | {t['leaked_px']} |",
        f"| switched instances (frames × tracks) | {t['switched_instances']} |",
        f"| frames with bleeding across depth edges / bled pixels (onto background) | {t['bleed_frames']} of {t['frames']} / {t['bled_px']} ({t['bled_onto_background_px']}) |",
        f"| frames with a part of an object under another object's id / pixels | {t['inconsistent_frames']} of {t['frames']} / {t['inconsistent_px']} |",
        f"| frames with two touching objects merged / pixels | {t['merge_frames']} of {t['merge_eligible_frames']} with touching objects / {t['merged_px']} |",
        f"| frames with an object split in two ids / pixels | {t['split_frames']} of {t['frames']} / {t['split_px']} |",
        f"| dropped instances | {t['dropped_instances']} of {t['instances']} |",
        f"| spurious fragments / pixels | {t['spurious_blobs']} / {t['spurious_px']} |",
        f"| foreground pixels with a wrong tracker id | {t['wrong_foreground_px']} of {t['foreground_px']} ({100 * t['wrong_foreground_fraction']:.2f}%) |",
        f"| description outliers | {d['outliers']} of {d['entries']} ({d['by_kind']}) |",
        f"| descriptions of the other object (switch runs) | {d['describes_other_object']} |",
        "",
    ]
    for run in ev["switch_runs"]:
        lines.append(f"- identity switch {run['objects'][0]} ↔ {run['objects'][1]}: frames {run['first_frame']}–{run['last_frame']} (0-based)")
    if ev["reentry"]:
        r = ev["reentry"]
        lines.append(f"- re-entry: {r['object']} returns at frame {r['frame']} with track {r['new_track']} (was {r['old_track']})")
    return "\n".join(lines) + "\n"


def generate_scene(spec: SceneSpec, seed: int, out: Path | str, *, spec_path: Path | None = None, overwrite: bool = False, progress: bool = True) -> dict:
    """Generate the scene described by `spec` with `seed` into `out`; returns the summary written to synth.json."""
    from tqdm import tqdm

    out = Path(out).resolve()  # `--out .` still has a name and a parent for the hidden sibling folder
    _check_target(out, overwrite)
    started = time.perf_counter()
    tmp = out.parent / f".{out.name}.synth-tmp"
    if tmp.exists():
        shutil.rmtree(tmp)  # left over from a crashed run into the same folder
    tmp.mkdir(parents=True)
    try:
        summary = _generate_into(spec, seed, tmp, out, spec_path, progress, tqdm)
        summary["seconds"] = round(time.perf_counter() - started, 2)
        write_json(tmp / MARKER, summary)
        if out.exists():
            old = out.parent / f".{out.name}.synth-old"
            if old.exists():
                shutil.rmtree(old)
            out.rename(old)
            tmp.rename(out)
            shutil.rmtree(old)
        else:
            tmp.rename(out)
    except SpecError as exc:
        raise input_error(spec_path or DEFAULT_SPEC, str(exc), "fix the spec file") from None
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)
    return summary


def _generate_into(spec: SceneSpec, seed: int, tmp: Path, out: Path, spec_path: Path | None, progress: bool, tqdm) -> dict:
    primitives = build_primitives(spec)
    cameras = orbit_cameras(spec, out / "images")
    view_names = [c.name for c in cameras]
    stems = [Path(n).stem for n in view_names]
    for sub in ("images", "ground_truth/ids", "ground_truth/depth", "object_mask", f"label/{spec.scene}"):
        (tmp / sub).mkdir(parents=True, exist_ok=True)

    images, gt_ids, gt_depth, surface_points, surface_colors = [], [], [], [], []
    bar = tqdm(cameras, desc="synth: ray casting", unit="view", disable=not progress)
    for camera, stem in zip(bar, stems):
        view = render_view(spec, primitives, camera)
        rgb8 = np.clip(np.round(view.rgb * 255.0), 0, 255).astype(np.uint8)
        Image.fromarray(rgb8).save(tmp / "images" / camera.name)
        write_track_mask(tmp / "ground_truth/ids" / f"{stem}.png", view.ids, bits=16)
        np.save(tmp / "ground_truth/depth" / f"{stem}.npy", view.depth)
        images.append(rgb8)
        gt_ids.append(view.ids)
        gt_depth.append(view.depth)
        surface_points.append(view.points)
        surface_colors.append(view.center_rgb)
        bar.set_postfix(objects=int(len(np.unique(view.ids)) - 1))

    rng_sparse = np.random.default_rng(np.random.SeedSequence([seed, 0x5FA5]))
    points, colors, tracks3d = sample_sparse_points(
        primitives, cameras, surface_points, surface_colors, spec.sparse.points, spec.sparse.min_track, rng_sparse
    )
    write_colmap_text(tmp / "sparse" / "0", cameras, points, colors, tracks3d)

    scale = spec.labels.scale
    for index, (camera, ids, rgb8) in enumerate(zip(cameras, gt_ids, images)):
        objects = []
        for k, obj in enumerate(spec.objects, start=1):
            mask = ids == k
            if mask.sum() < spec.labels.min_area_px:
                continue
            objects.append(label_object(obj.query, *mask_polygon_and_bbox(upscale_mask(mask, scale))))
        label_name = f"frame_{index + 1:05d}"
        write_lerf_label(
            tmp / "label" / spec.scene / f"{label_name}.json", f"{label_name}.jpg", camera.height * scale, camera.width * scale, objects
        )
        label_rgb = Image.fromarray(rgb8).resize((camera.width * scale, camera.height * scale), Image.NEAREST)
        label_rgb.save(tmp / "label" / spec.scene / f"{label_name}.jpg", quality=95)

    tracker = simulate_tracker(spec, gt_ids, seed, gt_depth)
    for stem, mask in zip(stems, tracker.masks):
        write_track_mask(tmp / "object_mask" / f"{stem}.png", mask, bits=8)
    descriptions, entries = describe_tracks(spec, tracker, gt_ids, view_names, seed)
    write_descriptions(tmp / "descriptions.json", descriptions)

    objects_json = [
        {"object_id": k, "name": o.name, "query": o.query, "tracks": [t.track_id for t in sorted(tracker.tracks, key=lambda t: t.first_frame) if t.object_id == k]}
        for k, o in enumerate(spec.objects, start=1)
    ]
    tracks_json = {
        str(t.track_id): {
            "object_id": t.object_id,
            "name": spec.objects[t.object_id - 1].name,
            "query": spec.objects[t.object_id - 1].query,
            "first_frame": t.first_frame,
            "last_frame": t.last_frame,
        }
        for t in tracker.tracks
    }
    write_json(tmp / "ground_truth" / "tracks.json", {"format": "sadgs-synth-tracks/1", "background_id": 0, "objects": objects_json, "tracks": tracks_json})

    report = _noise_summary(spec, tracker, view_names, entries)
    write_json(tmp / "noise_report.json", report)
    write_text(tmp / "noise_report.md", _noise_markdown(report, seed))
    _write_preview(tmp / "preview.png", images, gt_ids, tracker.masks)
    return {
        "format": SYNTH_FORMAT,
        "scene": spec.scene,
        "seed": seed,
        "spec_file": str(spec_path) if spec_path else "default (sadgs/synthetic/tabletop.yaml)",
        "views": len(cameras),
        "objects": len(spec.objects),
        "tracks": len(tracker.tracks),
        "sparse_points": int(len(points)),
        "wrong_foreground_fraction": report["totals"]["wrong_foreground_fraction"],
        "spec": spec_to_dict(spec),
    }
