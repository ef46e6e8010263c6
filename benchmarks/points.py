"""Benchmark the initialisation of captures without sparse points; print one JSON object.

    python benchmarks/points.py --fox ../shared/data/fox --fern ../shared/data/fern --iterations 3000

- `triangulation`: per capture (fox at --fox-downscale, fern at its images_8 size), the triangulation from the
  known poses (`sadgs.geometry.points`): wall and CPU seconds per image, points, mean reprojection error and
  track length, matching mode, pairs, and the 1-minute load average before and after (2 shared cores).
- `fern_reference`: our fern points against the points3D.bin that ships with fern (COLMAP at 4032×3024): the
  mean reprojection error of each (theirs scaled to our working resolution), the share of ours within 0.5, 1
  and 2% of their median depth from a nearby point of theirs, and the median distance.
- `geometry`: the fox geometry stage at the same iterations and preset from triangulated, random and frustum
  points (test PSNR/SSIM, initial and final Gaussians, training seconds), and the triangulated-minus-random
  PSNR gain. `--iterations 0` skips it.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import struct
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def _load() -> float:
    return round(os.getloadavg()[0], 2)


def _colmap_errors_and_width(sparse: Path) -> tuple[np.ndarray, int]:
    """Each point's mean reprojection error from a COLMAP points3D.bin, and the width of its first camera
    (cameras.bin: uint64 count, then int32 id, int32 model, uint64 width, uint64 height, params)."""
    data = (sparse / "points3D.bin").read_bytes()
    (count,) = struct.unpack_from("<Q", data, 0)
    offset, record = 8, struct.Struct("<Q3d3BdQ")
    errors = np.empty(count)
    for i in range(count):
        fields = record.unpack_from(data, offset)
        errors[i] = fields[7]
        offset += record.size + 8 * fields[8]
    width = struct.unpack_from("<iiQ", (sparse / "cameras.bin").read_bytes(), 8)[2]
    return errors, int(width)


def triangulation_figures(data: Path, run_dir: Path, cfg) -> tuple[dict, object, object]:
    from sadgs.geometry.points_stage import image_source, triangulated_points
    from sadgs.run_folder import RunFolder
    from sadgs.scene import load_scene

    scene = load_scene(data, cfg.data)
    run = RunFolder(run_dir)
    run.set_data(data)
    run.save_config(cfg)
    images = image_source(scene.train_cameras, cfg.data.max_cache_gb, scene.root)
    load_before = _load()
    result = triangulated_points(run, scene, cfg.data, cfg.geometry.triangulation, images, progress=False)
    r = result.report
    figures = {k: r[k] for k in ("images", "working_resolution", "points", "mean_reprojection_error_px",
                                 "median_reprojection_error_px", "median_epipolar_error_px", "mean_track_length",
                                 "features_per_image", "matching", "pairs", "verified_pairs", "depth_bounds",
                                 "seconds", "seconds_per_image")}
    figures["cpu_seconds_per_image"] = round(r["cpu_seconds"] / r["images"], 3)
    figures["load_avg_1min"] = [load_before, _load()]
    return figures, scene, result


def fern_reference(scene, result, sparse: Path) -> dict:
    from scipy.spatial import cKDTree

    theirs = np.asarray(scene.points, dtype=np.float64)
    errors, width = _colmap_errors_and_width(sparse)
    scale = scene.train_cameras[0].width / width
    depths = np.concatenate([(theirs @ c.world_to_camera[:3, :3].T + c.world_to_camera[:3, 3])[:, 2]
                             for c in scene.train_cameras])
    median_depth = float(np.median(depths[depths > 0]))
    distance, _ = cKDTree(theirs).query(np.asarray(result.points, dtype=np.float64))
    return {
        "ours_points": len(result.points),
        "theirs_points": len(theirs),
        "ours_mean_reprojection_error_px": result.report["mean_reprojection_error_px"],
        "theirs_mean_reprojection_error_px": round(float(errors.mean() * scale), 4),
        "theirs_resolution_scale": round(scale, 5),
        "their_median_depth": round(median_depth, 3),
        "share_within": {f"{100 * f:g}% of depth": round(float((distance <= f * median_depth).mean()), 4)
                         for f in (0.005, 0.01, 0.02)},
        "median_distance_over_depth": round(float(np.median(distance) / median_depth), 5),
    }


def geometry_figures(data: Path, base_cfg, runs: Path, iterations: int, triangulated_run: Path) -> dict:
    from sadgs.geometry.stage import run_geometry
    from sadgs.runtime import start_runtime

    runtime = start_runtime(base_cfg.runtime)
    out = {}
    for init in ("triangulate", "random", "frustum"):
        cfg = dataclasses.replace(base_cfg, geometry=dataclasses.replace(
            base_cfg.geometry, init=init, iterations=iterations, checkpoint_every=0))
        run_dir = triangulated_run if init == "triangulate" else runs / init
        started = time.perf_counter()
        metrics = run_geometry(data, run_dir, cfg, runtime, progress=False)
        out[init] = {"psnr": metrics["psnr"], "ssim": metrics["ssim"], "initial_points": metrics["init"]["points"],
                     "n_gaussians": metrics["n_gaussians"], "train_s": metrics["train_seconds"],
                     "wall_s": round(time.perf_counter() - started, 1), "load_avg_1min": _load()}
        print(json.dumps({"geometry": {init: out[init]}}), file=sys.stderr, flush=True)
    return {"iterations": iterations, "preset": base_cfg.preset, "backend": metrics["backend"],
            "resolution": metrics["resolution"], "inits": out,
            "triangulate_minus_random_db": round(out["triangulate"]["psnr"] - out["random"]["psnr"], 3),
            "triangulate_minus_frustum_db": round(out["triangulate"]["psnr"] - out["frustum"]["psnr"], 3)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--fox", type=Path, required=True)
    parser.add_argument("--fern", type=Path, required=True)
    parser.add_argument("--fox-downscale", type=int, default=4)
    parser.add_argument("--iterations", type=int, default=3000, help="geometry iterations per init (0: skip)")
    parser.add_argument("--preset", default="demo", choices=["paper", "demo"])
    parser.add_argument("--threads", type=int, default=0, help="CPU threads (0 = torch's default)")
    parser.add_argument("--out", type=Path, default=None, help="folder to keep the runs in (default: temporary)")
    args = parser.parse_args()

    from sadgs.config import preset

    base = preset(args.preset)
    base = dataclasses.replace(base, runtime=dataclasses.replace(base.runtime, threads=args.threads))
    fox_cfg = dataclasses.replace(base, data=dataclasses.replace(base.data, downscale=args.fox_downscale,
                                                                 missing_images="skip"))
    with tempfile.TemporaryDirectory() as tmp:
        runs = args.out or Path(tmp)
        result: dict = {"triangulation": {}}
        fox_figures, _, _ = triangulation_figures(args.fox, runs / "fox_triangulate", fox_cfg)
        result["triangulation"]["fox"] = fox_figures
        fern_figures, fern_scene, fern_points = triangulation_figures(args.fern, runs / "fern_triangulate", base)
        result["triangulation"]["fern"] = fern_figures
        result["fern_reference"] = fern_reference(fern_scene, fern_points, args.fern / "sparse" / "0")
        print(json.dumps(result), file=sys.stderr, flush=True)  # the triangulation figures while geometry trains
        if args.iterations > 0:
            result["geometry"] = {"fox": geometry_figures(args.fox, fox_cfg, runs, args.iterations, runs / "fox_triangulate")}
    json.dump(result, sys.stdout)
    sys.stdout.write("\n")


if __name__ == "__main__":
    main()
