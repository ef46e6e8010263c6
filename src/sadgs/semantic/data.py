"""What the semantic stage trains on: the frozen geometry, the training views with their tracker labels and
ground truth, and the targets (paper §SAD).

Targets: `anchor` (SAD) uses the consensus anchor a_k of the pixel's label; `per-view` (baseline) uses the
embedding of that view's own description of k (nearest described view in trajectory order when the view has
none, see `supervision.per_view_texts`), encoded with the anchors' encoder.

Background: the paper's L_sad covers Ω only; with `background_weight` > 0 the tracker's background pixels
are pulled to the normalised mean of `background_phrases` (see SemanticConfig.background_weight).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import torch

from sadgs.config import PipelineConfig, SemanticConfig
from sadgs.errors import SadgsError
from sadgs.priors.anchors import unit_vector
from sadgs.run_folder import RunFolder, text_cache_dir
from sadgs.runtime import Runtime
from sadgs.scene.types import Camera
from sadgs.semantic.supervision import BACKGROUND, build_label_maps, per_view_texts, read_masks
from sadgs.semantic.truth import GroundTruth


@dataclass
class TrainingView:
    """One training camera, with everything an iteration needs precomputed."""

    camera: Camera
    position: int
    """Index in the scene's camera list (trajectory order), for per-view targets."""
    viewmat: torch.Tensor
    K: torch.Tensor
    foreground: torch.Tensor
    """(P,) flat pixel indices of Ω (row-major)."""
    background: torch.Tensor
    """Flat indices of the tracker's background pixels (id 0), for the background term."""
    labels: torch.Tensor
    """(P,) the tracker's label at those pixels, as anchor indices."""
    true_ids: np.ndarray | None
    """(P,) ground-truth instance ids at those pixels, when the scene has ground truth."""

    @property
    def focal(self) -> float:
        """The focal length in pixels (geometric mean of fx and fy)."""
        return float(np.sqrt(self.camera.K[0, 0] * self.camera.K[1, 1]))


def background_target(encoder, phrases: list[str]) -> np.ndarray:
    """(D,) normalised mean embedding of `phrases`: what the background term pulls the tracker's background to
    (see SemanticConfig.background_phrases)."""
    return unit_vector(encoder.encode(list(phrases)).mean(axis=0))


def background_vector(data: SemanticData, reason: str) -> torch.Tensor:
    """(D,) on `data.device`: `background_target` of the run's non-blank `semantic.background_phrases`. With
    none left it is a SadgsError "semantic.background_phrases is empty" followed by `reason`, the caller's
    word on why a phrase is needed."""
    phrases = [p for p in data.scfg.background_phrases if p.strip()]
    if not phrases:
        raise SadgsError(f"semantic.background_phrases is empty{reason}")
    return torch.from_numpy(background_target(data.text_encoder(), phrases)).to(data.device)


class SemanticData:
    """A run's frozen geometry, anchors, training views and targets, loaded once on the run's device."""

    def __init__(self, run: RunFolder, cfg: PipelineConfig, runtime: Runtime) -> None:
        from sadgs.gaussians.ply import load_ply
        from sadgs.priors.anchors import load_anchors
        from sadgs.render import camera_tensors
        from sadgs.scene import load_scene

        self.run = run
        self.cfg = cfg
        self.scfg: SemanticConfig = cfg.semantic
        run.require_complete("geometry", f"run `sadgs geometry DATA --out {run.root}` first")
        run.require_complete("priors", f"run `sadgs priors {run.root}` first")
        priors = run.root / "priors"
        self.runtime = runtime
        self.device = runtime.device
        self.scene = load_scene(run.data_path(), cfg.data)
        train = self.scene.train_cameras
        if not train:
            raise SadgsError(f"{run.data_path()}: the scene has no training views")
        self.gaussians = load_ply(run.root / "geometry" / "point_cloud.ply").to(self.device)
        self.anchor_set = load_anchors(priors)
        masks = read_masks(priors / "masks", train)
        maps = build_label_maps(masks, [int(i) for i in self.anchor_set.ids], priors / "anchors.json")
        self.track_ids = maps.track_ids
        self.label_maps = maps
        vectors = np.asarray(self.anchor_set.vectors, dtype=np.float32)[maps.anchor_rows]
        self.initial_anchors = torch.from_numpy(vectors).to(self.device)
        self.anchor_dim = int(vectors.shape[1])

        self.truth = GroundTruth.find(run.data_path(), train)
        self.instance_of_label = self.truth.instances_of(self.track_ids) if self.truth else None
        positions = {c.name: i for i, c in enumerate(self.scene.cameras)}
        viewmats, Ks = camera_tensors(train, self.device)
        self.views: list[TrainingView] = []
        for i, camera in enumerate(train):
            flat = maps.labels[camera.name].reshape(-1)
            fg = np.flatnonzero(flat != BACKGROUND)
            bg = np.flatnonzero(masks[camera.name].reshape(-1) == 0)
            true_ids = self.truth.ids[camera.name].reshape(-1)[fg] if self.truth else None
            self.views.append(
                TrainingView(
                    camera,
                    positions[camera.name],
                    viewmats[i : i + 1],
                    Ks[i : i + 1],
                    torch.from_numpy(fg).to(self.device),
                    torch.from_numpy(bg).to(self.device),
                    torch.from_numpy(flat[fg]).to(self.device),
                    true_ids,
                )
            )
        g = self.gaussians
        # geometry is frozen: activate it once, without gradients
        self.means = g.means.detach()
        self.quats = g.quats.detach()
        self.scales = g.scales.detach()
        self.opacities = g.opacities.detach()
        self.per_view_targets = self._per_view_targets() if self.scfg.targets == "per-view" else None
        self.background_target = self._background_target() if self.scfg.background_weight > 0 else None

    def _per_view_targets(self) -> torch.Tensor:
        """(V_train, K, D): each training view's own description embedding of each kept track."""
        from sadgs.priors.formats import read_descriptions

        path = self.run.root / "priors" / "descriptions.json"
        texts = per_view_texts(read_descriptions(path), self.track_ids, self.scene.cameras, path)
        encoder = self.text_encoder()
        unique = sorted({t for per_view in texts for ts in per_view for t in ts})
        vectors = dict(zip(unique, encoder.encode(unique)))
        table = np.zeros((len(self.views), len(self.track_ids), self.anchor_dim), np.float32)
        for v, view in enumerate(self.views):
            for k, ts in enumerate(texts[view.position]):
                table[v, k] = unit_vector(np.mean([vectors[t] for t in ts], axis=0))
        return torch.from_numpy(table).to(self.device)

    def text_encoder(self):
        """The anchors' text encoder (checked against their dimension), with the run's text cache."""
        from sadgs.priors.text_encoders import get_text_encoder

        encoder_cfg = dataclasses.replace(self.cfg.text_encoder, name=self.anchor_set.encoder)
        encoder = get_text_encoder(encoder_cfg, text_cache_dir(self.run.root), self.device)
        if encoder.dim != self.anchor_dim:
            raise SadgsError(f"anchors are {self.anchor_dim}-d but encoder {encoder.name!r} gives {encoder.dim}-d vectors")
        return encoder

    def _background_target(self) -> torch.Tensor:
        return background_vector(self, " while semantic.background_weight > 0 (give a phrase, "
                                       "e.g. --semantic.background-phrases background, or set the weight to 0)")

    def render(self, view: TrainingView, features: torch.Tensor,
               background: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Rendered features (H·W, d), row-major, over `background` (d,) (default zero), and the H×W expected
        depth (no gradient)."""
        from sadgs.render import rasterize

        camera = view.camera
        out = rasterize(
            self.means,
            self.quats,
            self.scales,
            self.opacities,
            features,
            view.viewmat,
            view.K,
            camera.width,
            camera.height,
            backgrounds=(torch.zeros(1, features.shape[1], device=self.device) if background is None
                         else background.reshape(1, -1).to(device=self.device, dtype=features.dtype)),
            backend=self.runtime.backend,
        )
        rendered = out.colors[0].reshape(-1, features.shape[1])
        depth = torch.nan_to_num(out.depth[0, ..., 0].detach(), nan=0.0, posinf=0.0, neginf=0.0)
        return rendered, depth
