"""Sparse points for captures that have poses but none (LLFF without a model, transforms.json exports).

Two ways, both in the capture's own world frame:
- **triangulated** with COLMAP through pycolmap: SIFT on the CPU at a working resolution, the pairs chosen
  for the capture (exhaustive, sequential or overlapping frustums, from the known poses), COLMAP's point
  triangulator with every pose held fixed. Database, model and report go to RUN/points/; the capture
  folder is never written. Matches that contradict the poses' epipolar geometry stop the run: the images
  do not belong to the poses (e.g. a wrong order).
- **frustum** samples: points along the training cameras' rays between their near and far bounds (LLFF's
  bounds, else estimated from where the cameras' views overlap), coloured by the pixels they come from.

`sadgs points DATA --out RUN` runs the triangulation alone (`PointsCommand`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Optional, Sequence

import numpy as np
import tyro

from sadgs.config import DataConfig, GeometryConfig, PresetName, TriangulationConfig, to_dict
from sadgs.errors import input_error
from sadgs.geometry.sift import SEED, ImageSource, colmap_names, extract_features, match_pairs, quiet_colmap, working_size
from sadgs.scene.pycolmap_api import triangulation_unavailable
from sadgs.scene.types import Camera, Scene

STAGE = "points"
REPORT = "report.json"
MODEL = Path("sparse") / "0"
DATABASE = "database.db"


@dataclass
class PointSet:
    """Points in the capture's world frame with their colours, and how they were made."""

    points: np.ndarray
    """(N, 3) float32."""
    colors: np.ndarray
    """(N, 3) uint8."""
    report: dict[str, Any] = field(default_factory=dict)


# ---- geometry of the known cameras ---------------------------------------------------------------------
def _sees(points: np.ndarray, cam: Camera) -> np.ndarray:
    """Which world points (N, 3) lie in front of `cam` and project inside its image."""
    p = points @ cam.world_to_camera[:3, :3].T + cam.world_to_camera[:3, 3]
    z = p[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (p @ cam.K.T)[:, :2] / z[:, None]
    return (z > 1e-9) & (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cam.height)


def _rays(cam: Camera, pixels: np.ndarray) -> np.ndarray:
    """World-frame directions (N, 3) through pixel coordinates, scaled to unit camera z (so t is z-depth)."""
    d_cam = np.concatenate([pixels, np.ones((len(pixels), 1))], axis=1) @ np.linalg.inv(cam.K).T
    return d_cam @ cam.world_to_camera[:3, :3]


def _pixel_grid(cam: Camera, per_side: int) -> np.ndarray:
    """A per_side × per_side grid of pixel coordinates at cell centres over the whole image."""
    u = (np.arange(per_side) + 0.5) * cam.width / per_side
    v = (np.arange(per_side) + 0.5) * cam.height / per_side
    return np.stack(np.meshgrid(u, v), axis=-1).reshape(-1, 2)


GRID = 8
"""Rays per image side for the bounds estimate and the frustum overlaps (64 rays per view)."""
DEPTHS = 64
"""Depths per ray on the bounds estimate's log grid, 0.01 to 100 scene extents (16 per factor 10)."""
DEPTH_SAMPLES = 8
"""Depths per ray for the frustum overlaps, uniform in disparity between the bounds."""


def estimate_depth_bounds(cameras: Sequence[Camera], extent: float) -> np.ndarray:
    """(n, 2) near/far z-depths per camera from where the views overlap, for captures without bounds.

    Along rays through a grid over each image, a depth belongs to the scene when at least half as many other
    cameras see that point as see the best-seen point of the view: where the cameras look together. A view
    no other camera overlaps keeps the whole grid (0.01 to 100 extents)."""
    depths = extent * np.geomspace(1e-2, 1e2, DEPTHS)
    bounds = np.empty((len(cameras), 2))
    for i, cam in enumerate(cameras):
        dirs = _rays(cam, _pixel_grid(cam, GRID))
        points = (cam.center[None, None] + depths[None, :, None] * dirs[:, None, :]).reshape(-1, 3)
        seen = np.zeros(len(points))
        for j, other in enumerate(cameras):
            if j != i:
                seen += _sees(points, other)
        if seen.max() <= 0:
            bounds[i] = depths[0], depths[-1]
            continue
        kept = (seen >= 0.5 * seen.max()).reshape(len(dirs), DEPTHS).any(axis=0)
        bounds[i] = depths[kept].min(), depths[kept].max()
    return bounds


def depth_bounds(cameras: Sequence[Camera], extent: float) -> tuple[np.ndarray, str]:
    """(n, 2) near/far per camera: the capture's own (LLFF) bounds when every camera has them, else estimated."""
    if all(c.depth_range is not None for c in cameras):
        return np.array([c.depth_range for c in cameras], dtype=np.float64), "capture"
    return estimate_depth_bounds(cameras, extent), "estimated from the views' overlap"


def _disparity_samples(near: float, far: float, count: int) -> np.ndarray:
    return 1.0 / np.linspace(1.0 / near, 1.0 / far, count)


def frustum_overlap(cameras: Sequence[Camera], bounds: np.ndarray) -> np.ndarray:
    """(n, n) symmetric overlap of the views, for choosing pairs to match. For camera i, samples fill its
    frustum (grid rays × depths uniform in disparity between its bounds); camera j shares a sample it sees
    with weight cos θ, θ the angle between the two lines of sight to it (0 beyond 90°): opposite cameras see
    the same volume but not the same surfaces, and SIFT matches fade as the viewpoint turns. A pair's overlap
    is the smaller of its two mean shares; the diagonal is 0."""
    n = len(cameras)
    shared = np.zeros((n, n))
    for i, cam in enumerate(cameras):
        dirs = _rays(cam, _pixel_grid(cam, GRID))
        t = _disparity_samples(*bounds[i], DEPTH_SAMPLES)
        points = (cam.center[None, None] + t[None, :, None] * dirs[:, None, :]).reshape(-1, 3)
        sight_i = points - cam.center
        sight_i /= np.linalg.norm(sight_i, axis=1, keepdims=True)
        for j, other in enumerate(cameras):
            if j == i:
                continue
            sight_j = points - other.center
            sight_j /= np.maximum(np.linalg.norm(sight_j, axis=1, keepdims=True), 1e-12)
            cos = np.clip(np.sum(sight_i * sight_j, axis=1), 0.0, 1.0)
            shared[i, j] = np.mean(cos * _sees(points, other))
    return np.minimum(shared, shared.T)


def _top_neighbours(overlap: np.ndarray, k: int) -> list[set[int]]:
    """For each view, the k views overlapping it most (only views that overlap it at all)."""
    out = []
    for i, row in enumerate(overlap):
        order = [j for j in np.argsort(-row, kind="stable") if j != i and row[j] > 0]
        out.append(set(order[:k]))
    return out


def choose_pairs(cameras: Sequence[Camera], bounds: np.ndarray, cfg: TriangulationConfig) -> tuple[str, list[tuple[int, int]]]:
    """The matching mode (`auto` resolved, see `TriangulationConfig.matching`) and its pairs (i < j)."""
    n = len(cameras)
    k = max(1, min(cfg.neighbors, n - 1))
    mode = cfg.matching
    neighbours: Optional[list[set[int]]] = None
    if mode in ("auto", "frustum"):
        neighbours = _top_neighbours(frustum_overlap(cameras, bounds), k)
    if mode == "auto":
        if n <= 2 * k + 1:
            mode = "exhaustive"
        elif all(i + 1 in neighbours[i] for i in range(n - 1)):  # type: ignore[index]
            mode = "sequential"
        else:
            mode = "frustum"
    if mode == "exhaustive":
        pairs = [(i, j) for i in range(n) for j in range(i + 1, n)]
    elif mode == "sequential":
        pairs = [(i, j) for i in range(n) for j in range(i + 1, min(i + k, n - 1) + 1)]
    else:
        pairs = sorted({(min(i, j), max(i, j)) for i in range(n) for j in neighbours[i]})  # type: ignore[index]
    return mode, pairs


# ---- the frustum samples -------------------------------------------------------------------------------
def frustum_points(cameras: Sequence[Camera], images: ImageSource, bounds: np.ndarray, count: int,
                   rng: np.random.Generator) -> PointSet:
    """`count` points, the same number from each camera: a random pixel, a depth uniform in disparity between
    the camera's near and far bound (NeRF's sampling for unbounded depth), the pixel's colour."""
    per_camera = np.full(len(cameras), count // len(cameras))
    per_camera[: count % len(cameras)] += 1
    points, colors = [], []
    for i, (cam, m) in enumerate(zip(cameras, per_camera)):
        if m == 0:
            continue
        pixels = rng.random((m, 2)) * [cam.width, cam.height]
        near, far = bounds[i]
        t = 1.0 / (1.0 / near + rng.random(m) * (1.0 / far - 1.0 / near))
        points.append(cam.center + t[:, None] * _rays(cam, pixels))
        image = images(i)
        colors.append(image[pixels[:, 1].astype(int), pixels[:, 0].astype(int)])
    if not points:
        return PointSet(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8), {"method": "frustum"})
    return PointSet(np.concatenate(points).astype(np.float32), np.concatenate(colors).astype(np.uint8),
                    {"method": "frustum"})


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


# ---- the run-folder stage --------------------------------------------------------------------------------
def points_settings(scene: Scene, data_cfg: DataConfig, cfg: TriangulationConfig) -> dict[str, Any]:
    """What a triangulation depends on: a finished one with the same settings is reused."""
    return {"data": to_dict(data_cfg), "triangulation": to_dict(cfg), "images": [c.name for c in scene.train_cameras]}


def triangulated_points(run: Any, scene: Scene, data_cfg: DataConfig, cfg: TriangulationConfig, images: ImageSource,
                        *, progress: bool = True) -> PointSet:
    """RUN/points/ of `run` (a `sadgs.runs.RunFolder`): reused when complete with the same settings, else
    triangulated and recorded as the run's `points` stage."""
    from sadgs.io import read_json

    out_dir = run.root / STAGE
    settings = points_settings(scene, data_cfg, cfg)
    if run.is_complete(STAGE) and read_json(out_dir / REPORT).get("settings") == settings:
        return read_points(out_dir)
    with run.stage(STAGE) as record:
        result = triangulate(scene.train_cameras, images, scene.extent, cfg, out_dir, progress=progress,
                             where=scene.root, settings=settings)
        for rel in (DATABASE, MODEL / "points3D.bin", MODEL / "images.bin", MODEL / "cameras.bin", REPORT):
            record.output(out_dir / rel)
        record.metrics.update({k: result.report[k] for k in ("points", "mean_reprojection_error_px",
                                                               "mean_track_length", "seconds_per_image")})
    return result


def image_source(cameras: Sequence[Camera], max_cache_gb: float, root: Path) -> ImageSource:
    """The cameras' photos decoded once (sadgs.geometry.images.ImageCache), as uint8 arrays."""
    from sadgs.geometry.images import ImageCache

    cache = ImageCache(list(cameras), max_cache_gb, root, desc="images")
    return lambda i: np.round(cache[i].numpy() * 255).astype(np.uint8)


@dataclass
class PointsCommand:
    """Triangulate sparse points from the capture's known poses with COLMAP (pycolmap) into RUN/points/
    (database.db, sparse/0, report.json); the geometry stage of the same run then starts from them."""

    scene: Annotated[Path, tyro.conf.Positional, tyro.conf.arg(metavar="DATA")]
    """Capture folder (COLMAP, LLFF or transforms.json); it is only read."""
    out: Path
    """Run folder to write (an existing run's recorded config is the starting point)."""
    preset: PresetName = "paper"
    """Starting values of a new run (see `sadgs geometry --help`)."""
    data: DataConfig = field(default_factory=DataConfig)
    geometry: GeometryConfig = field(default_factory=GeometryConfig)

    def run(self) -> int:
        from sadgs.runs import RunFolder
        from sadgs.scene import load_scene

        run = RunFolder(self.out)
        cfg = run.stage_config(self.scene, self, self.preset)
        missing = triangulation_unavailable()
        if missing is not None:
            raise input_error(self.scene, missing, "install pycolmap>=4.2, or train with --geometry.init frustum")
        scene = load_scene(self.scene, cfg.data)
        run.set_data(self.scene)
        run.save_config(cfg)
        images = image_source(scene.train_cameras, cfg.data.max_cache_gb, scene.root)
        result = triangulated_points(run, scene, cfg.data, cfg.geometry.triangulation, images)
        r = result.report
        error = r["mean_reprojection_error_px"]
        print(f"points: {r['points']} points from {r['images']} views ({r['matching']} matching, {r['verified_pairs']}"
              f"/{r['pairs']} pairs verified), mean reprojection error "
              f"{'n/a' if error is None else f'{error:.2f} px'}, mean track length {r['mean_track_length']}, "
              f"{r['seconds_per_image']:.2f} s per view → {self.out / STAGE}")
        return 0
