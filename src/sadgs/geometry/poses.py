"""`sadgs poses SOURCE --out DATA`: camera poses from photos or a video alone, by structure from motion with
COLMAP (pycolmap), written as a standard COLMAP capture that every sadgs command and other 3DGS tools read.

Phases, each with its progress bar: the frames (`sadgs.geometry.frames`: a folder's photos, a video's
sharpest frames); SIFT at the working size with the keypoints stored at the full size (`sadgs.geometry.sift`);
matching, exhaustive or sequential (`pose_pairs`); COLMAP's incremental mapper; COLMAP's undistorter. DATA:

    images/             the registered images, undistorted to PINHOLE (COLMAP crops them to the valid pixels)
    sparse/0/           cameras, images, points3D (and COLMAP 4's rigs, frames) .bin of the undistorted model
    poses_report.json   images registered, mean reprojection error and track length, timings, settings

Everything is made in a temporary folder beside DATA and renamed at the end (`sadgs.io.atomic_folder`), so a
failed run leaves nothing behind. When the images do not all connect, the mapper makes several models: the
largest is kept with a warning naming what it drops; fewer registered images than `min_registered` of the
input is an error. `sadgs run` on a folder of photos or a video runs this first into RUN/poses (`poses_stage`).
"""

from __future__ import annotations

import os
import statistics
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
import tyro

from sadgs.config import PosesConfig, to_dict
from sadgs.errors import SadgsError, input_error
from sadgs.geometry.frames import JPEG_QUALITY, Frames, read_frames
from sadgs.geometry.sift import SEED, extract_features, match_pairs, quiet_colmap, working_size

STAGE = "poses"
REPORT = "poses_report.json"
MODEL = Path("sparse") / "0"
MODEL_FILES = ("cameras.bin", "images.bin", "points3D.bin")
SCRATCH = ".scratch"
"""Inside the folder being made: the database, the frames, the distorted models; removed before the rename."""
NAMES_SHOWN = 5
"""Image names listed in a warning about left-out images (then a count)."""


def check_settings(cfg: PosesConfig) -> None:
    """A value structure from motion cannot run with is a one-line error naming its flag."""
    problems = [(cfg.max_image_size >= 16, "max-image-size", cfg.max_image_size, "at least 16"),
                (cfg.max_features >= 1, "max-features", cfg.max_features, "at least 1"),
                (cfg.overlap >= 1, "overlap", cfg.overlap, "at least 1"),
                (cfg.loop_every >= 0, "loop-every", cfg.loop_every, "0 (off) or more"),
                (cfg.exhaustive_max >= 0, "exhaustive-max", cfg.exhaustive_max, "0 or more"),
                (cfg.focal_factor > 0, "focal-factor", cfg.focal_factor, "positive"),
                (0 < cfg.min_registered <= 1, "min-registered", cfg.min_registered, "in (0, 1]"),
                (cfg.frames >= 3, "frames", cfg.frames, "at least 3")]
    for ok, flag, value, wanted in problems:
        if not ok:
            raise SadgsError(f"--poses.{flag} {value}: must be {wanted}")


def sequential_pairs(n: int, cfg: PosesConfig) -> list[tuple[int, int]]:
    """COLMAP's sequential pairs in name order (each image with the next `overlap`, and with its quadratic
    neighbours i + 2^k, k < overlap), and the loop pass: every `loop_every`-th image with each other one."""
    pairs = set()
    for i in range(n):
        steps = set(range(1, cfg.overlap + 1))
        if cfg.quadratic_overlap:
            steps |= {2**k for k in range(cfg.overlap)}
        pairs |= {(i, i + d) for d in steps if i + d < n}
    if cfg.loop_every > 0:
        keys = range(0, n, cfg.loop_every)
        pairs |= {(a, b) for a in keys for b in keys if a < b}
    return sorted(pairs)


def pose_pairs(n: int, kind: Literal["images", "video"], cfg: PosesConfig) -> tuple[str, list[tuple[int, int]]]:
    """The matching mode (`auto` resolved for a source of `kind`, see `PosesConfig.matching`) and its pairs (i < j)."""
    mode = cfg.matching
    if mode == "auto":
        mode = "exhaustive" if kind == "images" and n <= cfg.exhaustive_max else "sequential"
    if mode == "exhaustive":
        return mode, [(i, j) for i in range(n) for j in range(i + 1, n)]
    return mode, sequential_pairs(n, cfg)


def _focal_priors(frames: Frames, cfg: PosesConfig) -> list[tuple[float, bool]]:
    """Per image, the starting focal length in pixels and whether it is a prior (EXIF) or COLMAP's guess; one
    shared camera takes the median of the images' EXIF values."""
    if cfg.single_camera:
        known = [f for f in frames.focals if f is not None]
        focals = [statistics.median(known) if known else None] * len(frames.names)
    else:
        focals = list(frames.focals)
    return [(f, True) if f is not None else (cfg.focal_factor * max(size), False) for f, size in zip(focals, frames.sizes)]


def _write_database(db_path: Path, frames: Frames, cfg: PosesConfig) -> Any:
    """The database with the cameras (one shared, or one per image), a trivial rig per camera and a frame per
    image, image i with id i + 1; returns it open."""
    import pycolmap

    database = pycolmap.Database.open(db_path)
    priors = _focal_priors(frames, cfg)
    camera = rig_id = None
    for i, (name, (width, height), (focal, is_prior)) in enumerate(zip(frames.names, frames.sizes, priors)):
        if camera is None or not cfg.single_camera:
            camera = pycolmap.Camera.create_from_model_name(i + 1, cfg.camera_model, focal, width, height)
            camera.has_prior_focal_length = is_prior
            database.write_camera(camera, use_camera_id=True)
            rig = pycolmap.Rig()
            rig.rig_id = i + 1
            rig.add_ref_sensor(camera.sensor_id)
            rig_id = database.write_rig(rig, use_rig_id=True)
        image = pycolmap.Image(name=name, camera_id=camera.camera_id, image_id=i + 1)
        database.write_image(image, use_image_id=True)
        frame = pycolmap.Frame()
        frame.frame_id = i + 1
        frame.rig_id = rig_id
        frame.add_data_id(image.data_id)
        database.write_frame(frame, use_frame_id=True)
    return database


def _map(db_path: Path, frames: Frames, out_dir: Path, bar: Any) -> dict[int, Any]:
    """COLMAP's incremental mapper with its defaults (seeded): {index: reconstruction}, one per model, each also
    written to `out_dir/<index>`. The bar counts registered images."""
    import pycolmap

    options = pycolmap.IncrementalPipelineOptions()
    options.random_seed = SEED
    options.mapper.random_seed = SEED
    options.triangulation.random_seed = SEED

    def advance(count: int) -> None:
        bar.update(max(0, min(count, bar.total - bar.n)))

    out_dir.mkdir(parents=True)
    return pycolmap.incremental_mapping(db_path, frames.folder, out_dir, options,
                                        initial_image_pair_callback=lambda: advance(2),
                                        next_image_callback=lambda: advance(1))


def _listed(names: list[str]) -> str:
    shown = ", ".join(names[:NAMES_SHOWN])
    return shown + (f" and {len(names) - NAMES_SHOWN} more" if len(names) > NAMES_SHOWN else "")


def largest_model(models: dict[int, Any], frames: Frames, cfg: PosesConfig) -> tuple[int, list[str]]:
    """The index of the model with the most registered images and the names it leaves out. Too few registered
    is a one-line error; a second model or unregistered images are a warning naming what is left out."""
    n = len(frames.names)
    fix = ("take the photos closer together, so that each part of the scene is in 3 or more of them, or pass "
           "only the photos of one place")
    if not models:
        raise input_error(frames.source, f"no two of the {n} images could be tied together (0 registered): they do "
                          "not overlap, or show too little texture to match", fix)
    best = max(models, key=lambda k: (models[k].num_reg_images(), -k))
    model = models[best]
    registered = {model.image(i).name for i in model.reg_image_ids()}
    dropped = [name for name in frames.names if name not in registered]
    several = f" (the largest of {len(models)} separate models)" if len(models) > 1 else ""
    if len(registered) < cfg.min_registered * n:
        raise input_error(frames.source, f"only {len(registered)} of {n} images registered{several}, fewer than "
                          f"--poses.min-registered {cfg.min_registered:g} of them: the images do not overlap enough", fix)
    if len(models) > 1:
        warnings.warn(f"{frames.source}: the images form {len(models)} separate models; kept the largest "
                      f"({len(registered)} of {n} images), dropping {len(dropped)}: {_listed(dropped)}", stacklevel=2)
    elif dropped:
        warnings.warn(f"{frames.source}: {len(dropped)} of {n} images could not be registered and are left out: "
                      f"{_listed(dropped)}", stacklevel=2)
    return best, dropped


def _undistort(model_dir: Path, frames: Frames, scratch: Path, out_dir: Path) -> None:
    """COLMAP's undistorter on the kept model: `out_dir/images` and `out_dir/sparse/0`."""
    import pycolmap

    undistorted = scratch / "undistorted"
    pycolmap.undistort_images(undistorted, model_dir, frames.folder, jpeg_quality=JPEG_QUALITY)
    os.replace(undistorted / "images", out_dir / "images")
    (out_dir / MODEL).mkdir(parents=True)
    for path in (undistorted / "sparse").iterdir():
        os.replace(path, out_dir / MODEL / path.name)


def make_capture(source: Path, out: Path, cfg: PosesConfig, *, progress: bool = True) -> dict[str, Any]:
    """Reconstruct `source` (a folder of photos or a video) into the capture folder `out`, which is replaced as
    a whole at the end; returns the report (also `out/poses_report.json`)."""
    import shutil

    import pycolmap
    from tqdm import tqdm

    from sadgs.io import atomic_folder, write_json
    from sadgs.scene.pycolmap_api import triangulation_unavailable

    source, out = Path(source), Path(out)
    check_settings(cfg)
    if source.exists() and (out.resolve() == source.resolve() or source.resolve().is_relative_to(out.resolve())):
        raise input_error(out, "is the source or holds it: writing the capture there would replace the photos",
                          "pass another --out")
    missing = triangulation_unavailable()
    if missing is not None:
        raise input_error(source, missing, "install pycolmap>=4.2")

    def bar(total: int, desc: str) -> Any:
        return tqdm(total=total, desc=f"poses: {desc}", disable=not progress, dynamic_ncols=True, mininterval=0.5)

    started, cpu_started = time.perf_counter(), time.process_time()
    seconds: dict[str, float] = {}
    with atomic_folder(out) as work, quiet_colmap():
        scratch = work / SCRATCH
        t = time.perf_counter()
        frames = read_frames(source, cfg, scratch / "frames", progress=progress)
        seconds["frames"] = time.perf_counter() - t
        n = len(frames.names)
        pycolmap.set_random_seed(SEED)
        db_path = scratch / "database.db"

        t = time.perf_counter()
        database = _write_database(db_path, frames, cfg)
        sizes = [working_size(w, h, cfg.max_image_size) for w, h in frames.sizes]
        with bar(n, "features") as b:
            keypoints = extract_features(database, lambda i: _rgb(frames.folder / frames.names[i]), sizes,
                                         cfg.max_features, b, stored_sizes=frames.sizes)
        database.close()
        seconds["features"] = time.perf_counter() - t

        t = time.perf_counter()
        mode, pairs = pose_pairs(n, frames.kind, cfg)
        with bar(len(pairs), f"matching ({mode})") as b:
            verified = match_pairs(db_path, frames.names, pairs, scratch, b)
            b.set_postfix(verified=verified, refresh=False)
        seconds["matching"] = time.perf_counter() - t

        t = time.perf_counter()
        with bar(n, "mapping (registered images)") as b:
            models = _map(db_path, frames, scratch / "models", b)
        best, dropped = largest_model(models, frames, cfg)
        model = models[best]
        seconds["mapping"] = time.perf_counter() - t

        t = time.perf_counter()
        with bar(1, "undistorting") as b:
            _undistort(scratch / "models" / str(best), frames, scratch, work)
            b.update(1)
        seconds["undistortion"] = time.perf_counter() - t
        shutil.rmtree(scratch)

        total = time.perf_counter() - started
        camera = model.cameras[min(model.cameras)]
        report = {
            "source": str(source.resolve()),
            "kind": frames.kind,
            "images": n,
            "registered": int(model.num_reg_images()),
            "models": len(models),
            "left_out": dropped,
            "mean_reprojection_error_px": round(float(model.compute_mean_reprojection_error()), 4),
            "mean_track_length": round(float(model.compute_mean_track_length()), 3),
            "points": int(model.num_points3D()),
            "camera": {"model": cfg.camera_model, "cameras": int(model.num_cameras()),
                       "focal_prior": "exif" if camera.has_prior_focal_length else f"{cfg.focal_factor:g} × longer side",
                       "params": [round(float(p), 6) for p in camera.params]},
            "working_resolution": sorted({f"{w}x{h}" for w, h in sizes}),
            "features_per_image": round(float(np.mean([len(k) for k in keypoints])), 1),
            "matching": mode,
            "pairs": len(pairs),
            "verified_pairs": verified,
            **({"video": frames.report} if frames.kind == "video" else {}),
            "seconds": {**{k: round(v, 3) for k, v in seconds.items()}, "total": round(total, 3)},
            "seconds_per_image": round(total / n, 3),
            "cpu_seconds": round(time.process_time() - cpu_started, 3),
            "pycolmap": pycolmap.__version__,
            "settings": to_dict(cfg),
        }
        write_json(work / REPORT, report)
    return report


def _rgb(path: Path) -> np.ndarray:
    """An image file as (H, W, 3) uint8, as COLMAP reads it (no EXIF rotation)."""
    from PIL import Image, UnidentifiedImageError

    from sadgs.errors import first_line

    try:
        with Image.open(path) as im:
            return np.asarray(im.convert("RGB"))
    except (UnidentifiedImageError, OSError, ValueError, SyntaxError) as exc:
        raise input_error(path.resolve(), f"cannot decode image ({first_line(exc)})", "re-export or remove it") from None


def summary(report: dict[str, Any]) -> str:
    """The report in one line, for the screen."""
    models = f"{report['models']} models, the largest kept" if report["models"] > 1 else "1 model"
    return (f"poses: {report['registered']} of {report['images']} images registered ({models}; {report['matching']} "
            f"matching, {report['verified_pairs']}/{report['pairs']} pairs verified), mean reprojection error "
            f"{report['mean_reprojection_error_px']:.2f} px, mean track length {report['mean_track_length']:.2f}, "
            f"{report['points']} points, {report['seconds_per_image']:.2f} s per image")


# ---- the run-folder stage --------------------------------------------------------------------------------
def recorded_source(run: Any) -> str | None:
    """The source a run's poses stage was made from (a `sadgs.run_folder.RunFolder`), or None."""
    return run.manifest().get("stages", {}).get(STAGE, {}).get("metrics", {}).get("source")


def check_source(run: Any, source: Path) -> None:
    """A run's poses belong to one source: another one is a one-line error."""
    recorded = recorded_source(run)
    if recorded is not None and Path(recorded) != Path(source).resolve():
        raise input_error(run.root, f"its poses were made from {recorded}, not {Path(source).resolve()}",
                          "pass the same source, or another --out for a new run")


def poses_stage(run: Any, source: Path, cfg: PosesConfig, *, progress: bool = True) -> None:
    """RUN/poses/ of `run` (a `sadgs.run_folder.RunFolder`) made from `source`, recorded as the run's `poses` stage."""
    out = run.root / STAGE
    with run.stage(STAGE) as record:
        report = make_capture(source, out, cfg, progress=progress)
        for rel in (REPORT, "images", *(MODEL / name for name in MODEL_FILES)):
            record.output(out / rel)
        record.metrics.update({k: report[k] for k in ("source", "images", "registered", "mean_reprojection_error_px",
                                                       "mean_track_length", "seconds_per_image")})
    print(summary(report), flush=True)


@dataclass
class PosesCommand:
    """Find the camera poses of a folder of photos or a video by structure from motion (COLMAP via pycolmap)
    and write a COLMAP capture: DATA/images (undistorted), DATA/sparse/0 and DATA/poses_report.json."""

    source: Annotated[Path, tyro.conf.Positional, tyro.conf.arg(metavar="SOURCE")]
    """A folder of photos (or a folder whose images/ holds them), or a video file; it is only read."""
    out: Path
    """The capture folder to create (DATA)."""
    overwrite: bool = False
    """Replace --out when it exists (only once the new capture is complete)."""
    poses: PosesConfig = field(default_factory=PosesConfig)

    def run(self) -> int:
        if self.out.exists() and not self.overwrite:
            raise input_error(self.out, "already exists", "pass --overwrite to replace it, or another --out")
        report = make_capture(self.source, self.out, self.poses)
        print(f"{summary(report)} → {self.out}")
        return 0
