"""Benchmark `sadgs poses` on real captures with their poses stripped; print one JSON object.

    python benchmarks/poses.py --fern ../shared/data/fern --bird ../shared/data/bird --iterations 800 --seeds 3

Per capture, its photos alone (fern: images_8, 504×378; bird: images, 544×960) are copied into a folder and
given to the installed `sadgs poses` with its defaults (1000-px working size), then:
- `poses`: registered / total, mean reprojection error and track length, matching, seconds and seconds per
  image (wall clock, with the 1-minute load average before and after: the machine's cores may be shared);
- `against_shipped`: the recovered cameras against the shipped ones after a similarity of the camera centres
  (`sadgs.geometry.pose_error`): rotation error in degrees, position error in % of the shipped scene's extent
  (`Scene.extent`: 1.1 × the largest distance of a training camera from their mean), in all and along / across
  the line of sight; where the shipped model gives each image its own focal length, the correlation of the
  along-sight offset with it (a focal length traded for depth moves a camera along its line of sight);
- `geometry`: test PSNR of `sadgs geometry` (demo preset, `--iterations`, `--seeds` seeds: at a few hundred
  iterations one seed's PSNR moves by tenths of a dB) on the shipped capture and on the recovered one at the
  same size, about 250 px on the longer side (the `--data.downscale` of each is printed), the same test views
  (every 8th name): per seed, their mean and the difference of the means.
`goals` checks the issue's: every image registered, median rotation error ≤ 1°, median position error ≤ 1% of
the extent, PSNR within 0.5 dB, ≤ 2 s per image.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

SADGS = Path(sys.executable).with_name("sadgs")
TARGET_SIDE = 250
"""Longer side (pixels) the geometry runs train and test at, on both captures of a scene."""


def _load() -> float:
    return round(os.getloadavg()[0], 2)


def _sadgs(*args: object) -> subprocess.CompletedProcess:
    result = subprocess.run([str(SADGS), *map(str, args)], capture_output=True, text=True)
    if result.returncode != 0:
        raise SystemExit(f"sadgs {' '.join(map(str, args))} failed:\n{result.stderr[-3000:]}")
    return result


def _downscale(data: Path) -> int:
    """The `--data.downscale` whose images load nearest to TARGET_SIDE on the longer side (it divides the
    capture's full resolution, which for fern's images_8 is 8 times what is on disk)."""
    from sadgs.config import DataConfig
    from sadgs.scene import load_scene

    def side(n: int) -> int:
        return max(max(c.width, c.height) for c in load_scene(data, DataConfig(downscale=n)).cameras)

    return min(range(1, 33), key=lambda n: abs(side(n) - TARGET_SIDE))


def _geometry(data: Path, iterations: int, seeds: int, runs: Path) -> dict:
    """`sadgs geometry` on `data` once per seed, each into its own run folder under `runs`."""
    downscale = _downscale(data)
    psnr, wall = [], []
    for seed in range(seeds):
        started = time.perf_counter()
        run = runs / f"seed{seed}"
        _sadgs("geometry", data, "--out", run, "--preset", "demo", "--data.downscale", downscale,
               "--geometry.iterations", iterations, "--geometry.seed", seed)
        metrics = json.loads((run / "geometry" / "metrics.json").read_text())
        psnr.append(round(metrics["psnr"], 3))
        wall.append(round(time.perf_counter() - started, 1))
    return {"downscale": downscale, "resolution": metrics["resolution"], "test_views": metrics["n_test_views"],
            "init": metrics["init"]["method"], "initial_points": metrics["init"]["points"], "psnr_per_seed": psnr,
            "psnr_mean": round(float(np.mean(psnr)), 3), "psnr_std": round(float(np.std(psnr)), 3), "wall_s": wall}


def _focal_correlation(recovered, reference) -> float | None:
    """Correlation between each camera's along-sight offset and the shipped model's focal length, when the
    shipped focal lengths differ between images (else None)."""
    from sadgs.geometry.pose_error import similarity

    by_name = {c.name: c for c in reference}
    pairs = [(c, by_name[c.name]) for c in recovered if c.name in by_name]
    focals = np.array([ref.K[0, 0] / ref.width for _, ref in pairs])
    if np.ptp(focals) <= 1e-6 * focals.mean():
        return None
    ours, theirs = np.stack([c.center for c, _ in pairs]), np.stack([c.center for _, c in pairs])
    s, R, t = similarity(ours, theirs)
    along = np.sum((ours @ (s * R).T + t - theirs) * np.stack([ref.world_to_camera[2, :3] for _, ref in pairs]), axis=1)
    return round(float(np.corrcoef(along, focals)[0, 1]), 3)


def capture_figures(name: str, shipped: Path, images: Path, work: Path, iterations: int, seeds: int) -> dict:
    from sadgs.config import DataConfig
    from sadgs.geometry.pose_error import pose_errors
    from sadgs.scene import load_scene

    photos = work / f"{name}_photos"
    shutil.copytree(images, photos)
    data = work / f"{name}_data"
    load_before = _load()
    started = time.perf_counter()
    _sadgs("poses", photos, "--out", data)
    wall = time.perf_counter() - started
    report = json.loads((data / "poses_report.json").read_text())
    figures: dict = {"poses": {
        "command": f"sadgs poses {name}_photos --out {name}_data",
        "registered": report["registered"], "images": report["images"], "models": report["models"],
        "mean_reprojection_error_px": report["mean_reprojection_error_px"],
        "mean_track_length": report["mean_track_length"], "points": report["points"],
        "matching": report["matching"], "pairs": report["pairs"], "working_resolution": report["working_resolution"],
        "features_per_image": report["features_per_image"], "camera": report["camera"],
        "seconds": report["seconds"], "seconds_per_image": report["seconds_per_image"],
        "wall_s_with_startup": round(wall, 1), "load_avg_1min": [load_before, _load()]}}
    reference = load_scene(shipped, DataConfig())
    recovered = load_scene(data, DataConfig())
    errors = pose_errors(recovered.cameras, reference.cameras, reference.extent)
    figures["against_shipped"] = {
        "shipped_format": reference.format, "cameras": errors["cameras"],
        "median_rotation_deg": round(errors["median_rotation_deg"], 3), "max_rotation_deg": round(errors["max_rotation_deg"], 3),
        "median_position_pct_extent": round(100 * errors["median_position"], 3),
        "max_position_pct_extent": round(100 * errors["max_position"], 3),
        "median_position_along_sight_pct": round(100 * errors["median_position_along_sight"], 3),
        "median_position_across_sight_pct": round(100 * errors["median_position_across_sight"], 3),
        "along_sight_vs_shipped_focal_correlation": _focal_correlation(recovered.cameras, reference.cameras)}
    print(json.dumps({name: figures}), file=sys.stderr, flush=True)
    if iterations > 0:
        ours = _geometry(data, iterations, seeds, work / f"{name}_runs_recovered")
        theirs = _geometry(shipped, iterations, seeds, work / f"{name}_runs_shipped")
        figures["geometry"] = {"iterations": iterations, "preset": "demo", "shipped": theirs, "recovered": ours,
                               "psnr_recovered_minus_shipped_db": round(ours["psnr_mean"] - theirs["psnr_mean"], 3),
                               "per_seed_difference_db": [round(a - b, 3) for a, b in zip(ours["psnr_per_seed"],
                                                                                          theirs["psnr_per_seed"])]}
    return figures


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--fern", type=Path, required=True)
    parser.add_argument("--bird", type=Path, required=True)
    parser.add_argument("--iterations", type=int, default=800, help="geometry iterations per run (0: skip)")
    parser.add_argument("--seeds", type=int, default=3, help="geometry runs per capture (seeds 0, 1, ...)")
    parser.add_argument("--out", type=Path, default=None, help="folder to keep the captures and runs in")
    args = parser.parse_args()

    import pycolmap

    with tempfile.TemporaryDirectory() as tmp:
        work = args.out or Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        result: dict = {"machine": {"cpus": os.cpu_count(), "load_avg_1min_start": _load(), "pycolmap": pycolmap.__version__},
                        "captures": {}}
        for name, shipped, images in (("fern", args.fern, args.fern / "images_8"), ("bird", args.bird, args.bird / "images")):
            result["captures"][name] = capture_figures(name, shipped, images, work, args.iterations, args.seeds)
        result["machine"]["load_avg_1min_end"] = _load()
    goals = {}
    for name, figures in result["captures"].items():
        poses, against = figures["poses"], figures["against_shipped"]
        goals[name] = {"every_image_registered": poses["registered"] == poses["images"],
                       "median_rotation_le_1deg": against["median_rotation_deg"] <= 1.0,
                       "median_position_le_1pct": against["median_position_pct_extent"] <= 1.0,
                       "s_per_image_le_2": poses["seconds_per_image"] <= 2.0}
        if "geometry" in figures:
            goals[name]["psnr_within_0.5db"] = abs(figures["geometry"]["psnr_recovered_minus_shipped_db"]) <= 0.5
    result["goals"] = goals
    json.dump(result, sys.stdout)
    sys.stdout.write("\n")


if __name__ == "__main__":
    main()
