"""What the viewer answers, independent of the browser: queries, objects, clicked splats, export, the 2D panel.

A session starts from a run folder and the run's config: the trained field through `SemanticField` (its
encoder, φ, temperature and canonical phrases; `query.relevancy_threshold` is the slider's start), or, when
the run has no complete semantic stage, the RGB geometry alone with a banner saying why. Every query is one
pass of the folded fast path over all Gaussians; moving the threshold or switching the colouring reuses it.
"""

from __future__ import annotations

import dataclasses
import threading
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import torch

from sadgs.config import PipelineConfig
from sadgs.errors import SadgsError
from sadgs.gaussians.model import Gaussians
from sadgs.query.field import SemanticField, check_query
from sadgs.query.relevancy import FoldedQuery, segment
from sadgs.run_folder import RunFolder, query_slug
from sadgs.runtime import Runtime
from sadgs.scene.types import Camera
from sadgs.viewer.splats import COLOUR_MODES, ColourMode, SplatArrays, normalised, pick, recolour, splat_arrays

EXPORT_FOLDER = "exports"
"""RUN/exports/: where "export selection" writes; the file name is the server's, never the browser's."""
PANEL_WIDTH = 320
"""Width in pixels of each half of the 2D panel (RGB | relevancy): a CPU renders it in well under a second."""


@dataclass(frozen=True)
class SceneObject:
    """One tracked object of `priors/anchors.json`: its readable name and the descriptions its anchor kept."""

    track_id: int
    name: str
    kept: tuple[str, ...]


@dataclass(frozen=True)
class QueryResult:
    """What the panel shows for the current query or object."""

    label: str
    matched: int
    total: int
    threshold: float
    best_index: int
    best_relevancy: float
    best_position: tuple[float, float, float]
    lowest: float
    highest: float

    def markdown(self) -> str:
        x, y, z = self.best_position
        return (f"**{self.label}**: {self.matched} of {self.total} Gaussians above {self.threshold:.2f} "
                f"(relevancy {self.lowest:.3f}–{self.highest:.3f})  \n"
                f"best: Gaussian {self.best_index}, r = {self.best_relevancy:.3f} at ({x:.3f}, {y:.3f}, {z:.3f})")


class ViewerSession:
    """The run's Gaussians, cameras and (when trained) semantic field, and the current query's state.

    Methods may be called from several browser callbacks at once; one lock keeps the state consistent."""

    def __init__(self, run: RunFolder, gaussians: Gaussians, cameras: Sequence[Camera], cfg: PipelineConfig,
                 runtime: Runtime, field: Optional[SemanticField] = None, objects: Sequence[SceneObject] = (),
                 anchor_vectors: Optional[np.ndarray] = None, banner: Optional[str] = None) -> None:
        self.run = run
        self.gaussians = gaussians
        self.cameras = list(cameras)
        self.cfg = cfg
        self.runtime = runtime
        self.field = field
        self.objects = list(objects)
        self.anchor_vectors = anchor_vectors
        self.banner = banner
        self.splats: SplatArrays = splat_arrays(gaussians)
        self.visible = self.splats.opacities[:, 0] >= cfg.query.min_opacity
        given = cfg.query.relevancy_threshold
        # An RGB-only run answers no query, so its slider only needs a value in range.
        self.threshold = field.threshold if field is not None else (0.5 if given is None else float(given))
        self.mode: ColourMode = "matches"
        self.label: Optional[str] = None
        self.relevancy: Optional[np.ndarray] = None
        self._folded: Optional[FoldedQuery] = None
        self._object_relevancy: Optional[np.ndarray] = None
        self.timings: dict[str, float] = {}
        """Milliseconds of the last text query: encode (text encoder + folding), relevancy (all Gaussians)."""
        self.lock = threading.RLock()

    # ---- opening a run --------------------------------------------------------------------------
    @classmethod
    def open(cls, run_dir: Path, cfg: PipelineConfig, runtime: Runtime) -> "ViewerSession":
        """The run's trained field, or its RGB geometry with a banner when the semantic stage is not complete."""
        from sadgs.gaussians.ply import load_ply
        from sadgs.scene import load_scene

        run = RunFolder(run_dir)
        if not run.root.is_dir():
            raise SadgsError(f"{run.root}: run folder not found (pass a folder made by `sadgs run` or `sadgs demo`)")
        if run.is_complete("semantic"):
            field = SemanticField.open(run.root, cfg, runtime)
            objects, vectors = _objects(run, field.head.out_dim)
            session = cls(run, field.gaussians, field.cameras, cfg, runtime, field=field, objects=objects,
                          anchor_vectors=vectors)
            session.warm_up()
            return session
        if not run.is_complete("geometry"):
            status = run.stage_status("geometry") or "missing"
            raise SadgsError(f"{run.root}: no trained Gaussians to show (the geometry stage is {status}; "
                             f"run `sadgs geometry DATA --out {run.root}` first)")
        status = run.stage_status("semantic")
        state = ("no semantic stage" if status is None else "the semantic stage's outputs are missing"
                 if status == "complete" else f"the semantic stage is {status}")
        banner = (f"RGB only: {state}, so text queries are off. Run `sadgs semantic {run.root}` "
                  "and reopen the viewer to query it.")
        gaussians = load_ply(run.root / "geometry" / "point_cloud.ply").to(runtime.device)
        cameras = load_scene(run.data_path(), cfg.data).cameras
        return cls(run, gaussians, cameras, cfg, runtime, banner=banner)

    @property
    def semantic(self) -> bool:
        """Whether text queries can be answered."""
        return self.field is not None

    def warm_up(self) -> None:
        """Load the text encoder and check the decoding settings now, so the first query is as fast as the rest
        and a bad setting fails at start-up, not in the browser."""
        if self.field is not None:
            self.field.folded([self.objects[0].name if self.objects else "object"])

    # ---- queries --------------------------------------------------------------------------------
    def query(self, text: str) -> QueryResult:
        """Relevancy of every Gaussian to a text (one folded pass); an empty or long text is a SadgsError."""
        field = self._require_field()
        text = check_query(text)
        start = time.perf_counter()
        folded = field.folded([text])
        encoded = time.perf_counter()
        relevancy = field.gaussian_relevancy(folded)[0]
        self.timings = {"encode_ms": (encoded - start) * 1e3, "relevancy_ms": (time.perf_counter() - encoded) * 1e3}
        return self._show(text, folded, relevancy)

    def highlight_object(self, index: int) -> QueryResult:
        """Relevancy of every Gaussian to one object's anchor, the vector the field was trained towards."""
        field = self._require_field()
        if self.anchor_vectors is None or not 0 <= index < len(self.objects):
            raise SadgsError(f"object {index}: this run has {len(self.objects)} objects in priors/anchors.json")
        folded = self._anchor_query(self.anchor_vectors[index])
        return self._show(self.objects[index].name, folded, field.gaussian_relevancy(folded)[0])

    def _show(self, label: str, folded: FoldedQuery, relevancy: torch.Tensor) -> QueryResult:
        with self.lock:
            self.label = label
            self._folded = folded
            self.relevancy = relevancy.detach().float().cpu().numpy()
            result = self.result()
        assert result is not None
        return result

    def _anchor_query(self, vectors: np.ndarray) -> FoldedQuery:
        """The fast-path decoder for anchor vectors (D,) or (K, D) with the run's relevancy mode and T."""
        return self._require_field().fold(vectors)

    def _require_field(self) -> SemanticField:
        if self.field is None:
            raise SadgsError(self.banner or "this run has no semantic field")
        return self.field

    def set_threshold(self, value: float) -> Optional[QueryResult]:
        """Move the relevancy threshold (no new decode)."""
        if not 0.0 <= value <= 1.0:
            raise SadgsError(f"threshold {value}: relevancy lies in [0, 1]")
        with self.lock:
            self.threshold = float(value)
            return self.result()

    def set_mode(self, mode: str) -> None:
        if mode not in COLOUR_MODES:
            raise SadgsError(f"colour mode {mode!r}: choose one of {', '.join(COLOUR_MODES)}")
        with self.lock:
            self.mode = mode  # type: ignore[assignment]

    def clear(self) -> None:
        """Back to the scene's own colours."""
        with self.lock:
            self.label, self.relevancy, self._folded = None, None, None

    def selected(self) -> Optional[np.ndarray]:
        """(N,) bool: the Gaussians above the threshold for the current query (None without a query)."""
        with self.lock:
            if self.relevancy is None:
                return None
            return segment(self.relevancy, self.threshold) & self.visible

    def result(self) -> Optional[QueryResult]:
        with self.lock:
            if self.relevancy is None or self.label is None:
                return None
            rel = self.relevancy
            best = int(np.argmax(rel))
            shown = rel[self.visible] if self.visible.any() else rel
            x, y, z = (float(v) for v in self.splats.centers[best])
            selected = self.selected()
            return QueryResult(
                label=self.label, matched=int(selected.sum()) if selected is not None else 0, total=len(rel),
                threshold=self.threshold, best_index=best, best_relevancy=float(rel[best]), best_position=(x, y, z),
                lowest=float(shown.min()), highest=float(shown.max()),
            )

    def colours(self) -> tuple[np.ndarray, np.ndarray]:
        """(rgbs, opacities) of every splat for the current query, threshold and colour mode."""
        with self.lock:
            return recolour(self.splats, self.relevancy, self.threshold, self.mode, self.visible)

    # ---- clicks ---------------------------------------------------------------------------------
    def object_of(self, index: int) -> Optional[tuple[str, float]]:
        """(name, relevancy to its anchor) of the object a Gaussian belongs to: the anchor it is most relevant
        to, when that relevancy passes the threshold; None for background or without anchors."""
        if self.field is None or self.anchor_vectors is None or not self.objects:
            return None
        with self.lock:
            if self._object_relevancy is None:
                folded = self._anchor_query(self.anchor_vectors)
                self._object_relevancy = self.field.gaussian_relevancy(folded).float().cpu().numpy()
            column = self._object_relevancy[:, index]
        k = int(np.argmax(column))
        return (self.objects[k].name, float(column[k])) if column[k] > self.threshold else None

    def describe_pick(self, origin: Sequence[float], direction: Sequence[float]) -> tuple[Optional[int], str]:
        """The Gaussian a click ray hits first and a line about it: object, relevancy to the current query."""
        index = pick(self.splats, np.asarray(origin), np.asarray(direction), self.visible)
        if index is None:
            return None, "no Gaussian under the cursor"
        x, y, z = (float(v) for v in self.splats.centers[index])
        text = f"Gaussian {index} at ({x:.3f}, {y:.3f}, {z:.3f})"
        owner = self.object_of(index)
        if self.field is not None:
            text += f": **{owner[0]}** (r = {owner[1]:.3f} to its anchor)" if owner else ": background (no anchor above the threshold)"
        with self.lock:
            if self.relevancy is not None:
                r = float(self.relevancy[index])
                state = "selected" if r > self.threshold else "not selected"
                text += f"; r = {r:.3f} to *{self.label}* ({state})"
        return index, text

    # ---- export and 2D panel --------------------------------------------------------------------
    def export_selection(self) -> tuple[Path, int]:
        """Write the current query's object as a standard 3DGS PLY into RUN/exports/ (name from query and
        threshold): the Gaussians `sadgs export --query.extract-masks threshold` selects (`sadgs.query.extract`) at
        the slider's threshold, so the export is what the slider shows."""
        from sadgs.gaussians.ply import save_ply
        from sadgs.query.extract import extract_objects

        with self.lock:
            folded, label, threshold = self._folded, self.label, self.threshold
        if folded is None or label is None or self.field is None:
            raise SadgsError("nothing to export: query a text or click an object first")
        selected = extract_objects(self.field, folded, threshold)[0].selected
        count = int(selected.sum())
        if count == 0:
            raise SadgsError(f"no Gaussian puts {self.cfg.query.extract_share:g} of its blending weight inside the masks "
                             f"r > {threshold:.2f} of {label!r}: lower the threshold first")
        path = self.run.root / EXPORT_FOLDER / f"{query_slug(label)}_{threshold:.2f}.ply"
        path.parent.mkdir(parents=True, exist_ok=True)
        mask = torch.from_numpy(selected).to(self.gaussians.means.device)
        save_ply(path, dataclasses.replace(self.gaussians.subset(mask), features=None).to("cpu"))
        return path, count

    @torch.no_grad()
    def render_view(self, camera: Camera) -> tuple[np.ndarray, str]:
        """The camera's RGB render beside its relevancy map for the current query (uint8 H×W×3), and a caption.

        Rendered with the run's backend; the low-pass is scaled by the focal length relative to training."""
        from sadgs.query.stage import heatmap
        from sadgs.render import render_gaussians

        trained_focal = float(self.cameras[0].K[1, 1]) if self.cameras else float(camera.K[1, 1])
        scale = float(camera.K[1, 1]) / trained_focal
        backend = self.runtime.backend
        rgb_out = render_gaussians(self.gaussians, [camera], backend=backend, pixel_scale=scale)
        rgb = (rgb_out.colors[0].clamp(0, 1).cpu().numpy() * 255).astype(np.uint8)
        with self.lock:
            folded, label = self._folded, self.label
        if folded is None or self.gaussians.features is None:
            return rgb, "RGB (no query)"
        features = render_gaussians(self.gaussians, [camera], channels="features", backend=backend,
                                    pixel_scale=scale).colors[0]
        rel = folded(features)
        rel = (rel if folded.single else rel[0]).float().cpu().numpy()
        alpha = rgb_out.alpha[0, ..., 0].cpu().numpy()
        covered = alpha > 0.5
        tinted = heatmap(normalised(rel, covered)).astype(np.float32) * alpha[..., None]
        gap = np.full((rgb.shape[0], 4, 3), 255, np.uint8)
        shown = rel[covered] if covered.any() else rel.reshape(-1)
        caption = (f"RGB | relevancy to *{label}* (turbo, min–max {float(shown.min()):.3f}–{float(shown.max()):.3f}), "
                   f"{backend} backend, {camera.width}×{camera.height}")
        return np.concatenate([rgb, gap, tinted.astype(np.uint8)], axis=1), caption


def _objects(run: RunFolder, dim: int) -> tuple[list[SceneObject], Optional[np.ndarray]]:
    """The run's objects from priors/anchors.json and their anchor vectors; none (with a warning) when the
    anchors are missing or do not match φ."""
    from sadgs.priors.anchors import load_anchors

    priors = run.root / "priors"
    if not (priors / "anchors.json").is_file():
        warnings.warn(f"{priors / 'anchors.json'}: not found, so the viewer lists no objects (rerun `sadgs priors`)")
        return [], None
    anchors = load_anchors(priors)
    if anchors.vectors.shape[1] != dim:
        warnings.warn(f"{priors / 'anchors.json'}: anchors are {anchors.vectors.shape[1]}-d but φ projects to "
                      f"{dim}-d, so the viewer lists no objects (rerun `sadgs semantic`)")
        return [], None
    objects = [SceneObject(track_id=i, name=n, kept=tuple(anchors.kept.get(i, ())))
               for i, n in zip(anchors.ids, anchors.names)]
    return objects, anchors.vectors
