"""Sparse points **triangulated** with COLMAP through pycolmap from a capture's known poses: SIFT on the CPU at
a working resolution, the pairs chosen for the capture (exhaustive, sequential or overlapping frustums), COLMAP's
point triangulator with every pose held fixed. Database, model and report go to the output folder; the capture
folder is never written. Matches that contradict the poses' epipolar geometry stop the run: the images do not
belong to the poses (e.g. a wrong order).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional, Sequence

import numpy as np

from sadgs.config import TriangulationConfig
from sadgs.errors import input_error
from sadgs.geometry.frustum import PointSet, choose_pairs, depth_bounds
from sadgs.geometry.sift import SEED, ImageSource, colmap_names, extract_features, match_pairs, quiet_colmap, working_size
from sadgs.scene.types import Camera

REPORT = "report.json"
MODEL = Path("sparse") / "0"
DATABASE = "database.db"


# ---- triangulation with pycolmap ---------------------------------------------------------------------------
def _fundamental(a: Camera, b: Camera, ka: np.ndarray, kb: np.ndarray) -> Optional[np.ndarray]:
    """F with x_b^T F x_a = 0 from the known poses (None for a pure rotation: no epipolar geometry)."""
    Ra, ta = a.world_to_camera[:3, :3], a.world_to_camera[:3, 3]
    Rb, tb = b.world_to_camera[:3, :3], b.world_to_camera[:3, 3]
    R = Rb @ Ra.T
    t = tb - R @ ta
    if np.linalg.norm(t) <= 1e-9 * max(np.linalg.norm(ta), np.linalg.norm(tb), 1.0):
        return None
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    return np.linalg.inv(kb).T @ tx @ R @ np.linalg.inv(ka)


def epipolar_errors(xa: np.ndarray, xb: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Per match, the mean pixel distance of each point from the epipolar line of the other."""
    ha = np.concatenate([xa, np.ones((len(xa), 1))], axis=1)
    hb = np.concatenate([xb, np.ones((len(xb), 1))], axis=1)
    lb = ha @ F.T  # lines in image b
    la = hb @ F  # lines in image a
    r = np.abs(np.sum(hb * lb, axis=1))
    with np.errstate(divide="ignore", invalid="ignore"):
        d = 0.5 * (r / np.hypot(lb[:, 0], lb[:, 1]) + r / np.hypot(la[:, 0], la[:, 1]))
    return d[np.isfinite(d)]


@dataclass
class _Views:
    """The pycolmap side of the training cameras: working-resolution cameras, names, keypoints."""

    cameras: list[Camera]
    names: list[str]
    sizes: list[tuple[int, int]]
    Ks: list[np.ndarray]
    keypoints: list[np.ndarray] = field(default_factory=list)


def _build_views(cameras: Sequence[Camera], max_image_size: int) -> _Views:
    sizes = [working_size(c.width, c.height, max_image_size) for c in cameras]
    Ks = []
    for c, (w, h) in zip(cameras, sizes):
        K = c.K.copy()
        K[0] *= w / c.width
        K[1] *= h / c.height
        Ks.append(K)
    return _Views(list(cameras), colmap_names([c.name for c in cameras]), sizes, Ks)


def _start_database(views: _Views, db_path: Path):
    """The database and the posed reconstruction, with the same camera, rig, frame and image ids (1..n)."""
    import pycolmap

    database = pycolmap.Database.open(db_path)
    reconstruction = pycolmap.Reconstruction()
    for i, (cam, name, (w, h), K) in enumerate(zip(views.cameras, views.names, views.sizes, views.Ks)):
        ident = i + 1
        camera = pycolmap.Camera(model="PINHOLE", width=w, height=h,
                                 params=[K[0, 0], K[1, 1], K[0, 2], K[1, 2]], camera_id=ident)
        database.write_camera(camera, use_camera_id=True)
        reconstruction.add_camera_with_trivial_rig(camera)
        database.write_rig(reconstruction.rig(ident), use_rig_id=True)
        image = pycolmap.Image(name=name, camera_id=ident, image_id=ident)
        reconstruction.add_image_with_trivial_frame(image, pycolmap.Rigid3d(cam.world_to_camera[:3, :4]))
        database.write_frame(reconstruction.frame(ident), use_frame_id=True)
        database.write_image(reconstruction.image(ident), use_image_id=True)
    return database, reconstruction


def _check_poses_agree(views: _Views, database, cfg: TriangulationConfig, where: Path) -> Optional[float]:
    """The median epipolar error of the verified matches under the known poses; a one-line error above
    `cfg.max_epipolar_error`. None when no pair was verified (nothing to check)."""
    import pycolmap

    pair_ids, geometries = database.read_two_view_geometries()
    errors = []
    for pair_id, geometry in zip(pair_ids, geometries):
        matches = np.asarray(geometry.inlier_matches)
        if len(matches) == 0:
            continue
        a, b = (int(x) - 1 for x in pycolmap.pair_id_to_image_pair(pair_id))
        F = _fundamental(views.cameras[a], views.cameras[b], views.Ks[a], views.Ks[b])
        if F is None:
            continue
        errors.append(epipolar_errors(views.keypoints[a][matches[:, 0], :2], views.keypoints[b][matches[:, 1], :2], F))
    if not errors or not sum(len(e) for e in errors):
        return None
    median = float(np.median(np.concatenate(errors)))
    if median > cfg.max_epipolar_error:
        raise input_error(
            where, f"poses and images disagree: matched features lie a median {median:.1f} px from the epipolar "
            f"lines the poses predict (at most {cfg.max_epipolar_error:g} px expected)",
            "check that each pose belongs to its image: the file names, and their order in poses_bounds.npy "
            "(sorted names) or transforms.json")
    return median


def _point_colors(reconstruction, views: _Views, images: ImageSource) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points (N, 3), the mean colour of each over its track (sampled from the training images), errors (N,)."""
    ids = sorted(reconstruction.point3D_ids())
    points = np.empty((len(ids), 3))
    sums = np.zeros((len(ids), 3))
    counts = np.zeros(len(ids))
    errors = np.empty(len(ids))
    rows: dict[int, list[tuple[int, int]]] = {}
    for row, pid in enumerate(ids):
        point = reconstruction.point3D(pid)
        points[row] = point.xyz
        errors[row] = point.error
        for element in point.track.elements:
            rows.setdefault(element.image_id - 1, []).append((row, element.point2D_idx))
    for i, observations in rows.items():
        image = images(i)
        cam, (w, h) = views.cameras[i], views.sizes[i]
        idx = np.array(observations)
        xy = views.keypoints[i][idx[:, 1], :2] * [cam.width / w, cam.height / h]
        px = np.clip(xy.astype(int), 0, [cam.width - 1, cam.height - 1])
        np.add.at(sums, idx[:, 0], image[px[:, 1], px[:, 0]])
        np.add.at(counts, idx[:, 0], 1)
    colors = np.round(sums / np.maximum(counts, 1)[:, None]).astype(np.uint8)
    for row, pid in enumerate(ids):
        reconstruction.point3D(pid).color = colors[row]
    return points.astype(np.float32), colors, errors


def require_two_views(cameras: Sequence[Camera], where: Path) -> None:
    """Triangulation needs two views: a one-line error otherwise."""
    if len(cameras) < 2:
        raise input_error(where, f"triangulation needs at least 2 training views, the capture has {len(cameras)}",
                          "use --geometry.init frustum or random")


def triangulate(cameras: Sequence[Camera], images: ImageSource, extent: float, cfg: TriangulationConfig,
                out_dir: Path, *, progress: bool = True, where: Optional[Path] = None,
                settings: Optional[dict[str, Any]] = None) -> PointSet:
    """Triangulate points seen by `cameras` (their poses fixed) into `out_dir` (database.db, sparse/0,
    report.json, pairs.txt), replacing it as a whole at the end; return the points with the report (which
    records `settings`). `where` names the capture in error messages."""
    import pycolmap
    from tqdm import tqdm

    from sadgs.io import atomic_folder, write_json

    where = where or out_dir
    require_two_views(cameras, where)
    started = time.perf_counter()
    cpu_started = time.process_time()
    bounds, bounds_source = depth_bounds(cameras, extent)
    mode, pairs = choose_pairs(cameras, bounds, cfg)
    views = _build_views(cameras, cfg.max_image_size)
    seconds: dict[str, float] = {}
    bar = tqdm(total=len(cameras) + len(pairs) + 1, desc="points: features", disable=not progress,
               dynamic_ncols=True, mininterval=0.5)
    with bar, atomic_folder(out_dir) as work:
        with quiet_colmap():
            pycolmap.set_random_seed(SEED)
            db_path = work / DATABASE
            database, reconstruction = _start_database(views, db_path)
            t = time.perf_counter()
            views.keypoints = extract_features(database, images, views.sizes, cfg.max_features, bar)
            database.close()
            seconds["features"] = time.perf_counter() - t

            bar.set_description(f"points: matching ({mode})")
            t = time.perf_counter()
            verified = match_pairs(db_path, views.names, pairs, work, bar)
            database = pycolmap.Database.open(db_path)
            median_epipolar = _check_poses_agree(views, database, cfg, where)
            database.close()
            seconds["matching"] = time.perf_counter() - t
            bar.set_postfix(features=int(np.mean([len(k) for k in views.keypoints])), verified=verified, refresh=False)

            bar.set_description("points: triangulating")
            t = time.perf_counter()
            (work / MODEL).mkdir(parents=True)
            (work / "no_images").mkdir()
            mapper = pycolmap.IncrementalPipelineOptions()
            mapper.extract_colors = False
            mapper.random_seed = SEED
            mapper.triangulation.random_seed = SEED
            model = (pycolmap.triangulate_points(reconstruction, db_path, work / "no_images", work / MODEL, options=mapper)
                     if verified else reconstruction)
            (work / "no_images").rmdir()
            points, colors, errors = _point_colors(model, views, images)
            model.write(work / MODEL)
            seconds["triangulation"] = time.perf_counter() - t
            bar.update(1)
            bar.set_postfix(points=len(points), verified=verified, refresh=False)
        total = time.perf_counter() - started
        report = {
            "method": "triangulate",
            "points": int(len(points)),
            "mean_reprojection_error_px": round(float(errors.mean()), 4) if len(errors) else None,
            "median_reprojection_error_px": round(float(np.median(errors)), 4) if len(errors) else None,
            "median_epipolar_error_px": None if median_epipolar is None else round(median_epipolar, 4),
            "mean_track_length": round(float(model.compute_mean_track_length()), 3) if len(points) else None,
            "images": len(cameras),
            "working_resolution": sorted({f"{w}x{h}" for w, h in views.sizes}),
            "features_per_image": round(float(np.mean([len(k) for k in views.keypoints])), 1),
            "matching": mode,
            "pairs": len(pairs),
            "verified_pairs": verified,
            "depth_bounds": bounds_source,
            "seconds": {**{k: round(v, 3) for k, v in seconds.items()}, "total": round(total, 3)},
            "seconds_per_image": round(total / len(cameras), 3),
            "cpu_seconds": round(time.process_time() - cpu_started, 3),
            "pycolmap": pycolmap.__version__,
            "settings": settings,
        }
        write_json(work / REPORT, report)
    return PointSet(points, colors, report)


def read_points(out_dir: Path) -> PointSet:
    """The points of a finished triangulation in `out_dir` (its model and report)."""
    import pycolmap

    from sadgs.io import read_json

    model = pycolmap.Reconstruction(out_dir / MODEL)
    ids = sorted(model.point3D_ids())
    points = np.array([model.point3D(i).xyz for i in ids], dtype=np.float32).reshape(-1, 3)
    colors = np.array([model.point3D(i).color for i in ids], dtype=np.uint8).reshape(-1, 3)
    return PointSet(points, colors, read_json(out_dir / REPORT))
