"""The semantic stage: per-Gaussian features f_i and the head φ, trained against the anchors with L_sad,
with GSFL refining the tracker's labels (paper §SAD, §GSFL, Eq. L_total = L_sad(M')).

Geometry is frozen (`RUN/geometry/point_cloud.ply`). Each iteration renders one training view's feature
map F and expected depth D with `sadgs.render.rasterize`, applies φ at the foreground pixels Ω only (the
only pixels the loss and GSFL read), lets GSFL turn the tracker's mask M_2D into M', and steps Adam on
{f_i} and φ. Anchors change only through the tracked-mask EMA (no gradient).

Background: the paper's L_sad covers Ω only; with `background_weight` > 0 the tracker's background pixels
(a fixed-size sample per iteration) are pulled to the normalised mean of the canonical query phrases, so
that queries do not light up untrained background (see SemanticConfig.background_weight).

Targets: `anchor` (SAD) uses the consensus anchor a_k of the pixel's label; `per-view` (baseline) uses
the embedding of that view's own description of k (nearest described view in trajectory order when the
view has none, see `supervision.per_view_texts`), encoded with the anchors' encoder; GSFL is off there.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from sadgs.config import PipelineConfig, SemanticConfig, differences, from_dict, to_dict
from sadgs.errors import SadgsError, input_error
from sadgs.io import atomic_path, write_json, write_text
from sadgs.priors.anchors import unit_vector
from sadgs.runs import RunFolder, text_cache_dir
from sadgs.runtime import Runtime, start_runtime
from sadgs.scene.types import Camera
from sadgs.semantic.gsfl import AnchorEMA, GSFLSchedule, depth_gradient_magnitude, gsfl_step
from sadgs.semantic.head import ProjectionHead, save_head
from sadgs.semantic.loss import sad_loss
from sadgs.semantic.supervision import BACKGROUND, build_label_maps, per_view_texts, read_masks
from sadgs.semantic.truth import GroundTruth, TruthReport, count_truth

CHECKPOINT_VERSION = 1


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


def background_target(encoder, phrases: list[str]) -> np.ndarray:
    """(D,) normalised mean embedding of `phrases`: what the background term pulls the tracker's background to
    (see SemanticConfig.background_phrases)."""
    return unit_vector(encoder.encode(list(phrases)).mean(axis=0))


class SemanticTrainer:
    """Loads a run's geometry and priors and trains (or resumes) its semantic field."""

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
        instance_of = self.truth.instances_of(self.track_ids) if self.truth else None
        self.instance_of_label = instance_of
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
        self.gsfl_on = self.scfg.gsfl.enabled and self.scfg.targets == "anchor"
        self.schedule = GSFLSchedule.from_config(self.scfg.gsfl, self.scfg.iterations)

    # ---- targets ------------------------------------------------------------------------------------
    def _per_view_targets(self) -> torch.Tensor:
        """(V_train, K, D): each training view's own description embedding of each kept track."""
        from sadgs.priors.formats import read_descriptions

        path = self.run.root / "priors" / "descriptions.json"
        texts = per_view_texts(read_descriptions(path), self.track_ids, self.scene.cameras, path)
        encoder = self._encoder()
        unique = sorted({t for per_view in texts for ts in per_view for t in ts})
        vectors = dict(zip(unique, encoder.encode(unique)))
        table = np.zeros((len(self.views), len(self.track_ids), self.anchor_dim), np.float32)
        for v, view in enumerate(self.views):
            for k, ts in enumerate(texts[view.position]):
                table[v, k] = unit_vector(np.mean([vectors[t] for t in ts], axis=0))
        return torch.from_numpy(table).to(self.device)

    def _encoder(self):
        from sadgs.priors.text_encoders import get_text_encoder

        encoder_cfg = dataclasses.replace(self.cfg.text_encoder, name=self.anchor_set.encoder)
        encoder = get_text_encoder(encoder_cfg, text_cache_dir(self.run.root), self.device)
        if encoder.dim != self.anchor_dim:
            raise SadgsError(f"anchors are {self.anchor_dim}-d but encoder {encoder.name!r} gives {encoder.dim}-d vectors")
        return encoder

    def _background_target(self) -> torch.Tensor:
        phrases = [p for p in self.scfg.background_phrases if p.strip()]
        if not phrases:
            raise SadgsError("semantic.background_phrases is empty while semantic.background_weight > 0 "
                             "(give a phrase, e.g. --semantic.background-phrases background, or set the weight to 0)")
        return torch.from_numpy(background_target(self._encoder(), phrases)).to(self.device)

    # ---- one view -----------------------------------------------------------------------------------
    def render(self, view: TrainingView, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Rendered features (H·W, d), row-major, and the H×W expected depth (no gradient)."""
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
            backgrounds=torch.zeros(1, features.shape[1], device=self.device),
            backend=self.runtime.backend,
        )
        rendered = out.colors[0].reshape(-1, features.shape[1])
        depth = torch.nan_to_num(out.depth[0, ..., 0].detach(), nan=0.0, posinf=0.0, neginf=0.0)
        return rendered, depth

    def _gsfl(self, view: TrainingView, projected: torch.Tensor, depth: torch.Tensor, anchors: torch.Tensor, step: int):
        gradient = depth_gradient_magnitude(depth).reshape(-1)[view.foreground]
        return gsfl_step(projected, view.labels, gradient, anchors, self.scfg.gsfl, self.schedule, step)

    # ---- training -----------------------------------------------------------------------------------
    def train(
        self, checkpoint: dict[str, Any] | None = None, on_step: Callable[[int], None] | None = None, progress: bool = True
    ) -> dict[str, Any]:
        """Train from scratch, or from a checkpoint's contents; `on_step(step)` runs after each iteration
        (a KeyboardInterrupt raised there behaves like Ctrl-C: checkpoint, then propagate)."""
        from tqdm import tqdm

        scfg = self.scfg
        out_dir = self.run.stage_dir("semantic")
        checkpoint_path = out_dir / "checkpoint.pt"
        state = TrainingState(self, scfg)
        if checkpoint is not None:
            state.restore(checkpoint, checkpoint_path)
        bar = tqdm(
            total=scfg.iterations, initial=state.step, desc="semantic", dynamic_ncols=True, mininterval=0.5, disable=not progress
        )
        started = time.perf_counter()
        try:
            while state.step < scfg.iterations:
                self._iteration(state)
                state.step += 1
                if on_step is not None:
                    on_step(state.step)
                last = state.loss_rows[-1]
                postfix = {"loss": f"{last[2]:.4f}"}
                if state.gsfl_rows:
                    postfix.update(C=f"{state.gsfl_rows[-1][4]:.3f}", upd=f"{state.gsfl_rows[-1][5]:.4f}")
                bar.set_postfix(postfix, refresh=False)
                bar.update(1)
                if scfg.checkpoint_every and state.step % scfg.checkpoint_every == 0 and state.step < scfg.iterations:
                    state.train_seconds += time.perf_counter() - started
                    started = time.perf_counter()
                    state.save(checkpoint_path)
        except KeyboardInterrupt:
            state.train_seconds += time.perf_counter() - started
            bar.close()
            state.save(checkpoint_path)
            raise
        bar.close()
        state.train_seconds += time.perf_counter() - started
        state.save(checkpoint_path)
        return self._finish(state, out_dir)

    def _iteration(self, state: "TrainingState") -> None:
        view_index = state.next_view()
        view = self.views[view_index]
        rendered, depth = self.render(view, state.features)
        projected = state.head(rendered[view.foreground])
        labels = view.labels
        if self.gsfl_on:
            result = self._gsfl(view, projected, depth, state.anchors, state.step)
            labels = result.labels
            fixed = broken = ""
            if self.instance_of_label is not None and result.refinement is not None:
                counts = count_truth(
                    view.labels.cpu().numpy(), labels.cpu().numpy(), view.true_ids, self.instance_of_label
                )
                fixed, broken = counts.fixed, counts.broken
            state.gsfl_rows.append(
                (state.step, view_index, int(result.active), result.tau_conf, result.mean_consistency, result.update_rate, fixed, broken)
            )
            if result.active and self.scfg.gsfl.anchor_ema:
                state.ema.accumulate(projected.detach(), view.labels)  # the tracked mask, not M'
        if self.per_view_targets is not None:
            targets = self.per_view_targets[view_index][labels]
        else:
            targets = state.anchors[labels]
        loss = sad_loss(projected, targets)
        if self.background_target is not None and view.background.numel():
            pick = torch.randint(view.background.numel(), (self.scfg.background_samples,), device=self.device)
            projected_bg = state.head(rendered[view.background[pick]])
            loss = loss + self.scfg.background_weight * sad_loss(projected_bg, self.background_target.expand_as(projected_bg))
        state.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        state.optimizer.step()
        state.loss_rows.append((state.step, view_index, float(loss.detach())))
        steps_active = state.step + 1 - self.schedule.warmup
        if (
            self.gsfl_on
            and self.scfg.gsfl.anchor_ema
            and steps_active > 0
            and steps_active % self.scfg.gsfl.anchor_every == 0
        ):
            state.anchors = state.ema.apply(state.anchors, self.scfg.gsfl.anchor_momentum)

    # ---- outputs ------------------------------------------------------------------------------------
    @torch.no_grad()
    def final_truth_pass(self, state: "TrainingState") -> TruthReport | None:
        """GSFL's refinement of every training view with the final field and the final τ_conf, vs GT."""
        if self.instance_of_label is None or not self.gsfl_on or not self.schedule.active(self.scfg.iterations - 1):
            return None
        report = TruthReport()
        for view in self.views:
            rendered, depth = self.render(view, state.features)
            result = self._gsfl(view, state.head(rendered[view.foreground]), depth, state.anchors, self.scfg.iterations - 1)
            report.frames[view.camera.name] = count_truth(
                view.labels.cpu().numpy(), result.labels.cpu().numpy(), view.true_ids, self.instance_of_label, result.refinement
            )
        return report

    def _finish(self, state: "TrainingState", out_dir: Path) -> dict[str, Any]:
        from sadgs.gaussians.ply import save_ply

        from sadgs.semantic.plots import plot_gsfl, plot_loss

        outputs: list[Path] = []
        g = dataclasses.replace(self.gaussians.to("cpu"), features=state.features.detach().cpu())
        save_ply(out_dir / "point_cloud.ply", g)
        save_head(state.head, out_dir, encoder=self.anchor_set.encoder)
        outputs += [out_dir / "point_cloud.ply", out_dir / "head.safetensors", out_dir / "head.json"]
        write_text(out_dir / "loss.csv", "step,view,loss\n" + "".join(f"{s},{v},{l:.6f}\n" for s, v, l in state.loss_rows))
        plot_loss(out_dir / "loss.png", [r[0] for r in state.loss_rows], [r[2] for r in state.loss_rows])
        outputs += [out_dir / "loss.csv", out_dir / "loss.png"]
        n = len(state.loss_rows)
        tail = [r[2] for r in state.loss_rows[-max(1, n // 10) :]]
        head_ = [r[2] for r in state.loss_rows[: max(1, n // 10)]]
        metrics: dict[str, Any] = {
            "iterations": self.scfg.iterations,
            "targets": self.scfg.targets,
            "gsfl": self.gsfl_on,
            "tracks": self.track_ids,
            "unanchored_mask_ids": self.label_maps.unanchored_ids,
            "ignored_anchor_ids": self.label_maps.unused_ids,
            "loss_first_tenth": float(np.mean(head_)) if n else None,
            "loss_last_tenth": float(np.mean(tail)) if n else None,
            "train_seconds": round(state.train_seconds, 3),
            "ms_per_iteration": round(1000 * state.train_seconds / max(n, 1), 3),
            "anchor_drift_min_cos": float(
                torch.nn.functional.cosine_similarity(state.anchors, self.initial_anchors, dim=-1).min()
            ),
        }
        if self.gsfl_on:
            rows = state.gsfl_rows
            header = "step,view,active,tau_conf,mean_consistency,update_rate,fixed,broken\n"
            write_text(
                out_dir / "gsfl.csv",
                header + "".join(f"{s},{v},{a},{t:.5f},{c:.6f},{u:.6f},{fx},{br}\n" for s, v, a, t, c, u, fx, br in rows),
            )
            plot_gsfl(out_dir / "gsfl.png", rows, self.schedule.warmup)
            outputs += [out_dir / "gsfl.csv", out_dir / "gsfl.png"]
            active = [r for r in rows if r[2]]
            last = active[-max(1, len(active) // 10) :] if active else []
            metrics["gsfl_warmup"] = self.schedule.warmup
            metrics["gsfl_final_mean_consistency"] = float(np.nanmean([r[4] for r in last])) if last else None
            metrics["gsfl_final_update_rate"] = float(np.mean([r[5] for r in last])) if last else None
            metrics["gsfl_mean_update_rate"] = float(np.mean([r[5] for r in active])) if active else None
            report = self.final_truth_pass(state)
            if report is not None:
                write_json(out_dir / "gsfl_truth.json", report.as_dict())
                write_text(out_dir / "gsfl_truth.csv", report.csv())
                outputs += [out_dir / "gsfl_truth.json", out_dir / "gsfl_truth.csv"]
                metrics["gsfl_truth"] = report.total().as_dict()
        metrics.update(device=str(self.device), backend=self.runtime.backend)
        write_json(out_dir / "metrics.json", metrics)
        outputs.append(out_dir / "metrics.json")
        metrics["outputs"] = outputs
        return metrics


class TrainingState:
    """Everything that changes while training, and its checkpoint (features, φ, Adam, anchors, EMA sums,
    step, view order and RNG, the logged rows), so that `--resume` continues exactly."""

    def __init__(self, trainer: SemanticTrainer, scfg: SemanticConfig) -> None:
        self.trainer = trainer
        self.scfg = scfg
        n = len(trainer.gaussians)
        generator = torch.Generator().manual_seed(scfg.seed)
        torch.manual_seed(scfg.seed)
        self.features = torch.nn.Parameter(
            (torch.randn(n, scfg.feature_dim, generator=generator) * scfg.init_feature_std).to(trainer.device)
        )
        self.head = ProjectionHead(scfg.feature_dim, scfg.hidden_dim, trainer.anchor_dim).to(trainer.device)
        self.optimizer = torch.optim.Adam(
            [
                {"params": [self.features], "lr": scfg.lr_features, "name": "features"},
                {"params": list(self.head.parameters()), "lr": scfg.lr_head, "name": "head"},
            ]
        )
        self.anchors = trainer.initial_anchors.clone()
        self.ema = AnchorEMA(len(trainer.track_ids), trainer.anchor_dim)
        self.rng = np.random.default_rng(scfg.seed)
        self.order: list[int] = []
        self.step = 0
        self.loss_rows: list[tuple] = []
        self.gsfl_rows: list[tuple] = []
        self.train_seconds = 0.0

    def next_view(self) -> int:
        """One view per iteration, each epoch a fresh random permutation of the training views."""
        if not self.order:
            self.order = [int(i) for i in self.rng.permutation(len(self.trainer.views))]
        return self.order.pop()

    def save(self, path: Path) -> None:
        state = {
            "version": CHECKPOINT_VERSION,
            "semantic": to_dict(self.scfg),
            "track_ids": self.trainer.track_ids,
            "n_gaussians": len(self.trainer.gaussians),
            "step": self.step,
            "features": self.features.detach().cpu(),
            "head": {k: v.cpu() for k, v in self.head.state_dict().items()},
            "optimizer": self.optimizer.state_dict(),
            "anchors": self.anchors.cpu(),
            "ema": self.ema.state_dict(),
            "rng": self.rng.bit_generator.state,
            "torch_rng": torch.get_rng_state(),
            "order": list(self.order),
            "loss_rows": self.loss_rows,
            "gsfl_rows": self.gsfl_rows,
            "train_seconds": self.train_seconds,
        }
        with atomic_path(path) as tmp:
            torch.save(state, tmp)

    def restore(self, data: dict[str, Any], path: Path) -> None:
        trainer = self.trainer
        if data["n_gaussians"] != len(trainer.gaussians) or data["track_ids"] != trainer.track_ids:
            raise input_error(path, "checkpoint was made from other geometry or priors", "rerun without --resume")
        with torch.no_grad():
            self.features.copy_(data["features"].to(trainer.device))
        self.head.load_state_dict(data["head"])
        self.optimizer.load_state_dict(data["optimizer"])
        self.anchors = data["anchors"].to(trainer.device)
        self.ema.load_state_dict(data["ema"])
        self.rng.bit_generator.state = data["rng"]
        torch.set_rng_state(data["torch_rng"])
        self.order = list(data["order"])
        self.step = int(data["step"])
        self.loss_rows = [tuple(r) for r in data["loss_rows"]]
        self.gsfl_rows = [tuple(r) for r in data["gsfl_rows"]]
        self.train_seconds = float(data["train_seconds"])


def read_checkpoint(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise input_error(path, "no checkpoint to resume from", "run without --resume to start afresh")
    try:
        data = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:  # torch raises many types for a damaged file
        raise input_error(path, f"corrupt checkpoint ({type(exc).__name__})", "delete it and rerun without --resume") from None
    if not isinstance(data, dict) or data.get("version") != CHECKPOINT_VERSION:
        raise input_error(path, "not a semantic checkpoint of this version", "delete it and rerun without --resume")
    return data


def run_semantic(
    run_dir: Path,
    semantic: SemanticConfig,
    runtime: Runtime | None = None,
    *,
    resume: bool = False,
    on_step: Callable[[int], None] | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """`sadgs semantic RUN`: train the run's semantic field and record the stage.

    `resume=True` continues from `RUN/semantic/checkpoint.pt` with the settings stored in it (differing
    command-line settings are named and ignored), as the geometry stage does. Without `runtime`, the run's
    recorded runtime section is resolved.
    """
    if semantic.iterations <= 0:
        raise SadgsError(f"--semantic.iterations must be positive, got {semantic.iterations}")
    run = RunFolder(run_dir)
    if not run.root.is_dir():
        raise input_error(run.root, "run folder not found", "create it with `sadgs geometry DATA --out RUN`")
    checkpoint_path = run.root / "semantic" / "checkpoint.pt"
    checkpoint = None
    if resume:
        checkpoint = read_checkpoint(checkpoint_path)
        saved = from_dict(SemanticConfig, checkpoint["semantic"])
        ignored = differences(semantic, saved, "semantic")
        if ignored:
            print(f"resuming with the checkpoint's settings (command line → checkpoint): {', '.join(ignored)}")
        semantic = saved
    elif checkpoint_path.exists() and run.stage_status("semantic") in ("running", "interrupted"):
        raise input_error(
            checkpoint_path, "an unfinished semantic run is here", "pass --resume to continue it, or delete RUN/semantic to start over"
        )
    cfg = dataclasses.replace(run.load_config(), semantic=semantic)
    runtime = runtime or start_runtime(cfg.runtime)
    trainer = SemanticTrainer(run, cfg, runtime)
    with run.stage("semantic") as record:
        run.save_config(cfg)
        metrics = trainer.train(checkpoint, on_step=on_step, progress=progress)
        for path in metrics.pop("outputs"):
            record.output(path)
        record.metrics.update({k: v for k, v in metrics.items() if not isinstance(v, (list, dict))})
    return metrics
