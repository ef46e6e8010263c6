"""A trained semantic field opened for querying: Gaussians with features, φ, its text encoder, the cameras.

`SemanticField.open(run_dir, ...)` checks the run (one-line errors for a missing semantic stage, features
that do not match φ, a head trained against another encoder's dimension) and gives relevancy maps per view
and relevancy per Gaussian through the folded fast path.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import torch

from sadgs.config import PipelineConfig, TextEncoderConfig
from sadgs.errors import SadgsError, input_error
from sadgs.gaussians.model import Gaussians
from sadgs.priors.anchors import Anchors, load_anchors
from sadgs.priors.text_encoders import TextEncoder, get_text_encoder
from sadgs.query.calibration import Calibration, derive_calibration, named_anchors
from sadgs.query.relevancy import FoldedQuery, QueryIndependent
from sadgs.run_folder import RunFolder, text_cache_dir
from sadgs.runtime import Runtime
from sadgs.scene.types import Camera
from sadgs.semantic.head import AnchorMixture, Head


MAX_QUERY_CHARS = 200
"""A query is a short phrase; the text encoders truncate long inputs (MiniLM at 256 word pieces, CLIP at 77
tokens) without a word, so a paragraph would be scored on its first words only."""


def check_query(text: str) -> str:
    """The query text stripped; an empty or paragraph-long one is a one-line error."""
    stripped = text.strip()
    if not stripped:
        raise SadgsError("empty query: give a text such as \"red apple\"")
    if len(stripped) > MAX_QUERY_CHARS:
        raise SadgsError(f"query of {len(stripped)} characters starting {stripped[:30]!r}: at most {MAX_QUERY_CHARS} "
                         "(a short phrase such as \"red apple\")")
    return stripped


@dataclass
class SemanticField:
    run: RunFolder
    gaussians: Gaussians
    head: Head
    encoder_name: str
    cameras: list[Camera]
    cfg: PipelineConfig
    """The run's config (with this command's overrides): decoding, query and text-encoder sections."""
    runtime: Runtime
    _query_independent: Optional[QueryIndependent] = field(default=None, repr=False)

    @property
    def device(self) -> torch.device:
        return self.runtime.device

    @functools.cached_property
    def encoder(self) -> TextEncoder:
        """Loaded on first use, so that bad views or queries fail before a model loads."""
        encoder = get_text_encoder(
            TextEncoderConfig(name=self.encoder_name, batch_size=self.cfg.text_encoder.batch_size),
            text_cache_dir(self.run.root), self.device,
        )
        if encoder.dim != self.head.out_dim:
            raise input_error(
                self.run.root / "semantic" / "head.json", f"φ projects to {self.head.out_dim}-d but {encoder.name} gives {encoder.dim}-d"
            )
        return encoder

    @classmethod
    def open(cls, run_dir: Path, cfg: PipelineConfig, runtime: Runtime) -> "SemanticField":
        from sadgs.gaussians.ply import load_ply
        from sadgs.scene import load_scene
        from sadgs.semantic.head import load_head

        run = RunFolder(run_dir)
        if not run.root.is_dir():
            raise input_error(run.root, "run folder not found")
        if not run.is_complete("semantic"):
            status = run.stage_status("semantic")
            state = f"the semantic stage is {status}" if status else "no semantic stage"
            raise SadgsError(f"{run.root}: {state} (finish it with `sadgs semantic {run.root}` first)")
        semantic = run.root / "semantic"
        head, encoder_name = load_head(semantic)
        if isinstance(head, AnchorMixture):  # a lifted field: the frozen geometry and each Gaussian's π
            from sadgs.semantic.lift import read_lift

            gaussians = load_ply(run.root / "geometry" / "point_cloud.ply")
            gaussians = dataclasses.replace(gaussians, features=read_lift(semantic, len(gaussians), head.feature_dim))
        else:
            gaussians = load_ply(semantic / "point_cloud.ply")
        if gaussians.features is None or gaussians.features.shape[1] != head.feature_dim:
            got = 0 if gaussians.features is None else gaussians.features.shape[1]
            raise input_error(
                semantic / "point_cloud.ply", f"has {got} f_sem_* features but φ expects {head.feature_dim}", "rerun `sadgs semantic`"
            )
        scene = load_scene(run.data_path(), cfg.data)
        device = runtime.device
        return cls(run, gaussians.to(device), head.to(device).eval(), encoder_name, scene.cameras, cfg, runtime)

    def select_views(self, names: Sequence[str]) -> list[Camera]:
        """Cameras by image name or stem; default: the test views, or all views when there are none."""
        if not names:
            test = [c for c in self.cameras if c.split == "test"]
            return test or list(self.cameras)
        by_name = {c.name: c for c in self.cameras} | {Path(c.name).stem: c for c in self.cameras}
        unknown = [n for n in names if n not in by_name]
        if unknown:
            some = ", ".join(c.name for c in self.cameras[:5]) + (", ..." if len(self.cameras) > 5 else "")
            raise SadgsError(f"unknown view {unknown[0]!r} in {self.run.data_path()} (views are image names: {some})")
        return [by_name[n] for n in names]

    def folded(self, queries: Sequence[str]) -> FoldedQuery:
        """The fast-path decoder for these query texts with the configured relevancy mode and temperature."""
        if not queries:
            raise SadgsError("no query: give a text such as \"red apple\"")
        texts = [check_query(q) for q in queries]
        return self.fold(self.encoder.encode(texts))

    def _check_decoding(self) -> None:
        decoding = self.cfg.decoding
        if not decoding.canonical_phrases:
            raise SadgsError("--decoding.canonical-phrases is empty (the paper uses: object things stuff texture)")
        if decoding.temperature is not None and not decoding.temperature > 0:
            raise SadgsError(f"--decoding.temperature {decoding.temperature}: must be > 0 (the paper's default is 0.1)")
        if not decoding.negative_margin >= 0:
            raise SadgsError(f"--decoding.negative-margin {decoding.negative_margin}: must be >= 0")
        threshold = self.cfg.query.relevancy_threshold
        if threshold is not None and not 0 <= threshold <= 1:
            raise SadgsError(f"--query.relevancy-threshold {threshold}: must be in [0, 1]")

    @functools.cached_property
    def canonical_embeddings(self) -> np.ndarray:
        self._check_decoding()
        return self.encoder.encode(list(self.cfg.decoding.canonical_phrases))

    @functools.cached_property
    def anchors(self) -> Anchors:
        """The run's anchors (priors/anchors.*): the scene-aware mode's negatives and the calibration."""
        path = self.run.root / "priors" / "anchors.json"
        if not path.is_file():
            raise input_error(path, "not found: the scene-aware relevancy and the derived calibration need the run's "
                              "anchors", "run `sadgs priors` first, or give --decoding.relevancy canonical with "
                              "--decoding.temperature and --query.relevancy-threshold")
        return load_anchors(self.run.root / "priors")

    @functools.cached_property
    def calibration(self) -> Optional[Calibration]:
        """T and the mask threshold derived from the run (None when both are given)."""
        self._check_decoding()
        if self.cfg.decoding.temperature is not None and self.cfg.query.relevancy_threshold is not None:
            return None
        anchors = self.anchors
        texts = sorted({t for track in anchors.ids for t in anchors.kept.get(track, [])})
        describes = [{k for k, track in enumerate(anchors.ids) if text in anchors.kept.get(track, [])} for text in texts]
        return derive_calibration(anchors.vectors, self.encoder.encode(texts) if texts else np.zeros((0, anchors.dim)),
                                  describes, self.canonical_embeddings, self.cfg.decoding.relevancy,
                                  self.cfg.decoding.negative_margin)

    @property
    def temperature(self) -> float:
        """The configured T, or the derived one when it is None."""
        given = self.cfg.decoding.temperature
        return float(given) if given is not None else self.calibration.temperature

    @property
    def threshold(self) -> float:
        """The configured mask threshold, or the derived one when it is None."""
        given = self.cfg.query.relevancy_threshold
        return float(given) if given is not None else self.calibration.threshold

    def decoding_summary(self) -> dict:
        """What decoded the relevancy, for query.json, the eval JSON and report.json."""
        out = {"relevancy": self.cfg.decoding.relevancy, "temperature": round(self.temperature, 5),
               "relevancy_threshold": round(self.threshold, 5),
               "temperature_source": "derived" if self.cfg.decoding.temperature is None else "given",
               "threshold_source": "derived" if self.cfg.query.relevancy_threshold is None else "given"}
        if self.calibration is not None:
            out["calibration"] = self.calibration.to_dict()
        return out

    def named(self, query_embeddings: np.ndarray) -> Optional[np.ndarray]:
        """(Q, K) the anchors each query names in the scene-aware mode; None in the canonical mode."""
        if self.cfg.decoding.relevancy == "canonical":
            return None
        vectors = self.anchors.vectors
        if vectors.shape[1] != self.canonical_embeddings.shape[1]:
            raise input_error(self.run.root / "priors" / "anchors.json",
                              f"anchors are {vectors.shape[1]}-d but {self.encoder.name} gives "
                              f"{self.canonical_embeddings.shape[1]}-d", "rerun `sadgs priors` with this encoder")
        return named_anchors(query_embeddings, vectors, "scene", self.cfg.decoding.negative_margin)

    def fold(self, query_embeddings: np.ndarray, temperature: Optional[float] = None) -> FoldedQuery:
        """The fast-path decoder of unit query embeddings (Q, D); T defaults to `self.temperature`."""
        self._check_decoding()
        named = self.named(np.atleast_2d(query_embeddings))
        return FoldedQuery(self.head, query_embeddings, self.canonical_embeddings,
                           self.temperature if temperature is None else temperature,
                           anchors=None if named is None else self.anchors.vectors, named=named)

    @torch.no_grad()
    def render_features(self, camera: Camera) -> torch.Tensor:
        """(H, W, d) rendered semantic features of one view (zero where nothing was rendered).

        A scene camera rendered at another size (`query.cameras.camera_at_size`, e.g. at the label
        resolution) keeps the training resolution's low-pass (see `render_gaussians`'s pixel_scale)."""
        from sadgs.render import render_gaussians

        trained = next((c for c in self.cameras if c.name == camera.name), camera)
        scale = math.sqrt(camera.width * camera.height / (trained.width * trained.height))
        return render_gaussians(self.gaussians, [camera], channels="features", background=self.head.empty(),
                                backend=self.runtime.backend, pixel_scale=scale).colors[0]

    @torch.no_grad()
    def render_rgb(self, camera: Camera) -> np.ndarray:
        """(H, W, 3) float RGB in [0, 1] of the trained Gaussians in one camera, at its size (see `render_features`)."""
        from sadgs.render import render_gaussians

        trained = next((c for c in self.cameras if c.name == camera.name), camera)
        scale = math.sqrt(camera.width * camera.height / (trained.width * trained.height))
        rgb = render_gaussians(self.gaussians, [camera], channels="rgb", backend=self.runtime.backend,
                               pixel_scale=scale).colors[0]
        return rgb.clamp(0.0, 1.0).cpu().numpy()

    def relevancy_maps(self, camera: Camera, folded: FoldedQuery) -> torch.Tensor:
        """(Q, H, W) relevancy of each folded query in one view."""
        rel = folded(self.render_features(camera))
        return rel if not folded.single else rel[None]

    def gaussian_relevancy(self, folded: FoldedQuery) -> torch.Tensor:
        """(Q, N) relevancy of φ(f_i) per Gaussian; Gaussians below `min_opacity` get 0. The query-independent
        part is computed once per field, so each further query costs one hidden layer and one dot."""
        features = self.gaussians.features
        if self._query_independent is None or not self._query_independent.serves(folded):
            self._query_independent = folded.query_independent(features)
        rel = folded.decode_with(features, self._query_independent)
        opaque = self.gaussians.opacities >= self.cfg.query.min_opacity
        return rel * opaque[None].to(rel.dtype)

    def means(self) -> np.ndarray:
        return self.gaussians.means.detach().cpu().numpy()
