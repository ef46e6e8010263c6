"""The lifted semantic field (`--semantic.method lift`): SAD's anchors put on the Gaussians in closed form.

SAD's supervision is piecewise constant: every foreground pixel's target is its tracked object's anchor a_k.
With the geometry frozen, the per-Gaussian statistic that distillation approximates can be computed directly:
v_ik = Σ_views Σ_pixels w_ip [M(p) = k], where w_ip = α_i T_i is Gaussian i's blending weight at pixel p, and
the tracker's background pixels vote for one more row, the background. Rendering a constant x_ik = 1 per
present label and backpropagating the labels' indicator masks gives every v_ik as ∂/∂x_ik: one render and one
backward pass per training view. π_i = v_i / Σ_k v_ik is a distribution over the objects and the background
(a Gaussian no training view sees is background); φ(π) = Σ_k π_k a_k puts it in text space, with the
background's vector the normalised mean of `semantic.background_phrases`. φ is linear
(`semantic.head.AnchorMixture`), so a query, an export, an evaluation and the viewer read a lifted field
exactly as a distilled one, and a query over N Gaussians costs K + 1 numbers per Gaussian.

GSFL as rounds (the paper's Algorithm 1 on this field): in round r each training view renders π, each
foreground pixel gets the paper's consistency C (the rendered Σ π_k a_k against its tracked label's anchor,
times the same geometric term), the three gates relabel M → M' (from the tracker's M every round), and the
votes are recomputed from M' (a pixel the adaptive gates relabel to background votes for the background
row). τ_conf ramps from `tau_conf_start` to `tau_conf_end` over the rounds. The
anchor EMA keeps distilled features and the anchors aligned while both move; a lifted field is a mixture of
the fixed anchors, so the EMA has no counterpart here and is not run.

On disk (RUN/semantic/): `lift.safetensors` holds `objects` (N, k) int32, each Gaussian's k strongest rows of
the anchor table (row K is the background; −1 pads a Gaussian with fewer), `weights` (N, k) float32, π over
those (summing to 1), and `anchors` (K + 1, D) float32; `lift.json` the format, k, the tracks and the encoder;
`head.json`/`head.safetensors` φ. At k = 8 that is 64 bytes per Gaussian, 61 MB at 1M Gaussians whatever the
number of objects; computing (and rendering, once opened) holds π densely, 4 (K + 1) bytes per Gaussian: 804 MB
at 1M Gaussians × 200 objects.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch

from sadgs.config import SemanticConfig, to_dict
from sadgs.errors import input_error
from sadgs.io import atomic_path, read_json, write_json, write_text
from sadgs.semantic.data import SemanticData, TrainingView, background_vector
from sadgs.semantic.gates import BackgroundTarget, anchor_similarity, relabel_view
from sadgs.semantic.gsfl import GSFLRow
from sadgs.semantic.head import AnchorMixture, save_head
from sadgs.semantic.truth import TruthReport, count_truth
from sadgs.semantic.state import CHECKPOINT_VERSION
from sadgs.training import StepHook, run_training

LIFT_FORMAT = "sadgs-lift/1"
class RoundRow(NamedTuple):
    """One training view of one relabelling round (gsfl_rounds.csv's row)."""

    round: int
    view: int
    tau_conf: float
    mean_consistency: float
    update_rate: float
    fixed: int | str
    """Ground-truth counts of the relabelling ("" where the scene has no ground truth)."""
    broken: int | str


ROUND_COLUMNS = RoundRow._fields
"""One row per view of each GSFL round in `gsfl_rounds.csv` (fixed/broken: ground-truth counts, "" without)."""


def round_tau(cfg: SemanticConfig, round_: int) -> float:
    """τ_conf of GSFL round `round_` (1-based): linear from `tau_conf_start` to `tau_conf_end` over the rounds."""
    rounds, g = cfg.gsfl.rounds, cfg.gsfl
    return g.tau_conf_end if rounds <= 1 else g.tau_conf_start + (g.tau_conf_end - g.tau_conf_start) * (round_ - 1) / (rounds - 1)


def strongest(votes: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(objects, weights): each row's k largest votes renormalised to a distribution (−1 / 0 past its nonzero
    ones); a row without votes, a Gaussian no view sees, is all background (the last column)."""
    k = min(k, votes.shape[1])
    values, objects = votes.topk(k, dim=1)
    total = values.sum(dim=1, keepdim=True)
    unseen = total[:, 0] <= 0
    weights = torch.where(total > 0, values / total.clamp_min(1e-30), torch.zeros_like(values))
    objects = torch.where(weights > 0, objects, torch.full_like(objects, -1))
    objects[unseen, 0], weights[unseen, 0] = votes.shape[1] - 1, 1.0
    return objects.to(torch.int32), weights.to(torch.float32)


def dense(objects: torch.Tensor, weights: torch.Tensor, width: int) -> torch.Tensor:
    """(N, width) π from the stored (objects, weights)."""
    pi = torch.zeros(objects.shape[0], width, dtype=torch.float32, device=weights.device)
    keep = objects >= 0
    rows = torch.arange(objects.shape[0], device=weights.device)[:, None].expand_as(objects)
    pi[rows[keep], objects[keep].long()] = weights[keep]
    return pi


class LiftState:
    """The votes of the pass under way and the field of the last finished one; one iteration is one view of one
    pass (pass 0 votes with the tracker's masks, pass r ≥ 1 is GSFL round r), so the shared training loop gives
    the progress bar, the checkpoints and Ctrl-C."""

    def __init__(self, data: SemanticData, scfg: SemanticConfig, vectors: torch.Tensor) -> None:
        self.data, self.scfg = data, scfg
        self.vectors = vectors  # (K + 1, D): the anchors, then the background
        self.n_objects = vectors.shape[0] - 1
        self.empty = AnchorMixture(vectors).empty().to(data.device)  # what no Gaussian covers renders to
        self.rounds = scfg.gsfl.rounds if scfg.gsfl.enabled else 0
        self.total = (self.rounds + 1) * len(data.views)
        self.votes = torch.zeros(len(data.gaussians), vectors.shape[0], dtype=torch.float64, device=data.device)
        self.objects: torch.Tensor | None = None
        self.weights: torch.Tensor | None = None
        self.pi: torch.Tensor | None = None
        self.step = 0
        self.train_seconds = 0.0
        self.rows: list[RoundRow] = []
        self.truth = TruthReport()

    def view_labels(self, view: TrainingView, foreground_labels: torch.Tensor) -> torch.Tensor:
        """(H·W,) label per pixel: anchor rows on Ω, K on the tracker's background, −1 elsewhere (unanchored ids)."""
        camera = view.camera
        labels = torch.full((camera.height * camera.width,), -1, dtype=torch.long, device=self.data.device)
        labels[view.background] = self.n_objects
        labels[view.foreground] = foreground_labels.long()
        return labels

    def vote(self, view: TrainingView, labels: torch.Tensor) -> None:
        """Add one view's Σ_p w_ip [label(p) = k] for the labels present in it."""
        present = torch.unique(labels[labels >= 0])
        if present.numel() == 0:
            return
        column = torch.full((self.votes.shape[1],), -1, dtype=torch.long, device=labels.device)
        column[present] = torch.arange(present.numel(), device=labels.device)
        probe = torch.ones(len(self.data.gaussians), present.numel(), device=self.data.device, requires_grad=True)
        with torch.enable_grad():
            rendered, _ = self.data.render(view, probe)  # (H·W, P): Σ_i w_ip per pixel, once per present label
            pixels = torch.nonzero(labels >= 0).squeeze(1)
            rendered[pixels, column[labels[pixels]]].sum().backward()
        self.votes[:, present] += probe.grad.to(torch.float64)

    @torch.no_grad()
    def relabel(self, view: TrainingView, tau: float):
        """GSFL's gates on one view's Ω with the current field: (M' on Ω, the refinement, mean C). The adaptive
        gates' background target is the background's row, its spread that of the tracker's background pixels."""
        cfg = self.scfg.gsfl
        rendered, depth = self.data.render(view, self.pi, self.empty)
        projected = rendered[view.foreground] @ self.vectors
        background = None
        if view.background.numel():
            own = anchor_similarity(rendered[view.background] @ self.vectors, self.vectors[self.n_objects:])[:, 0]
            background = BackgroundTarget(self.vectors[self.n_objects], own)
        refinement, score = relabel_view(cfg, tau, projected, view.labels, depth, view.foreground,
                                         self.vectors[: self.n_objects], view.focal, background)
        return refinement.labels, refinement, float(score.mean()) if score.numel() else float("nan")

    def iteration(self) -> None:
        views = self.data.views
        pass_, index = divmod(self.step, len(views))
        view = views[index]
        foreground = view.labels
        if pass_ > 0:
            tau = round_tau(self.scfg, pass_)
            foreground, refinement, mean_c = self.relabel(view, tau)
            fixed: int | str = ""
            broken: int | str = ""
            if self.data.instance_of_label is not None and view.true_ids is not None:
                counts = count_truth(view.labels.cpu().numpy(), foreground.cpu().numpy(), view.true_ids,
                                     self.data.instance_of_label, refinement)
                fixed, broken = counts.fixed, counts.broken
                if pass_ == self.rounds:
                    self.truth.frames[view.camera.name] = counts
            self.rows.append(RoundRow(pass_, index, tau, mean_c, refinement.update_rate, fixed, broken))
        self.vote(view, self.view_labels(view, foreground))
        self.step += 1
        if index == len(views) - 1:  # the pass is complete: its votes are the field
            self.objects, self.weights = strongest(self.votes, self.scfg.lift_objects)
            self.pi = dense(self.objects, self.weights, self.votes.shape[1])
            self.votes.zero_()

    def postfix(self) -> dict[str, str]:
        shown = {"pass": f"{min(self.step // len(self.data.views), self.rounds)}/{self.rounds}"}
        if self.rows:
            shown.update(C=f"{self.rows[-1].mean_consistency:.3f}", upd=f"{self.rows[-1].update_rate:.4f}")
        return shown

    def save_checkpoint(self, path: Path) -> None:
        state = {
            "version": CHECKPOINT_VERSION, "method": "lift", "semantic": to_dict(self.scfg),
            "track_ids": self.data.track_ids, "n_gaussians": len(self.data.gaussians), "step": self.step,
            "votes": self.votes.cpu(), "objects": None if self.objects is None else self.objects.cpu(),
            "weights": None if self.weights is None else self.weights.cpu(), "rows": [tuple(r) for r in self.rows],
            "truth": {name: counts.__dict__ for name, counts in self.truth.frames.items()},
            "train_seconds": self.train_seconds,
        }
        with atomic_path(path) as tmp:
            torch.save(state, tmp)

    def restore(self, saved: dict[str, Any], path: Path) -> None:
        from sadgs.semantic.truth import TruthCounts

        if saved.get("method") != "lift" or saved.get("version") != CHECKPOINT_VERSION:
            raise input_error(path, "not a checkpoint of the lifted field", "rerun without --resume")
        if saved["n_gaussians"] != len(self.data.gaussians) or saved["track_ids"] != self.data.track_ids:
            raise input_error(path, "checkpoint was made from other geometry or priors", "rerun without --resume")
        device = self.data.device
        self.step, self.train_seconds = int(saved["step"]), float(saved["train_seconds"])
        self.votes = saved["votes"].to(device=device, dtype=torch.float64)
        if saved["objects"] is not None:
            self.objects, self.weights = saved["objects"].to(device), saved["weights"].to(device)
            self.pi = dense(self.objects, self.weights, self.votes.shape[1])
        self.rows = [RoundRow(*r) for r in saved["rows"]]
        self.truth = TruthReport({name: TruthCounts(**counts) for name, counts in saved["truth"].items()})


def lift_vectors(data: SemanticData) -> torch.Tensor:
    """(K + 1, D): the consensus anchors, then the background's vector (the normalised mean of the phrases)."""
    background = background_vector(data, ": the lifted field's background needs a text "
                                         "(e.g. --semantic.background-phrases background)")
    return torch.cat([data.initial_anchors, background[None]]).to(torch.float32)


@torch.no_grad()
def mask_agreement(state: LiftState) -> float:
    """Share of the labelled pixels of the training views (Ω and the tracker's background) whose rendered π
    puts its largest weight on the tracker's label."""
    agree = total = 0
    for view in state.data.views:
        rendered, _ = state.data.render(view, state.pi, state.empty)
        labels = state.view_labels(view, view.labels)
        kept = labels >= 0
        agree += int((rendered[kept].argmax(dim=1) == labels[kept]).sum())
        total += int(kept.sum())
    return agree / total if total else float("nan")


def write_lift(out_dir: Path, state: LiftState, encoder: str) -> list[Path]:
    from safetensors.torch import save_file

    with atomic_path(out_dir / "lift.safetensors") as tmp:
        save_file({"objects": state.objects.cpu().contiguous(), "weights": state.weights.cpu().contiguous(),
                   "anchors": state.vectors.cpu().contiguous()}, str(tmp))
    write_json(out_dir / "lift.json", {"format": LIFT_FORMAT, "objects_per_gaussian": int(state.objects.shape[1]),
                                       "tracks": state.data.track_ids, "encoder": encoder,
                                       "background_phrases": list(state.scfg.background_phrases)})
    save_head(AnchorMixture(state.vectors.cpu()), out_dir, encoder=encoder)
    return [out_dir / "lift.safetensors", out_dir / "lift.json", out_dir / "head.safetensors", out_dir / "head.json"]


def read_lift(directory: Path, n_gaussians: int, width: int) -> torch.Tensor:
    """(N, K + 1) π of a lifted field's folder, checked against the geometry and φ."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    path = Path(directory) / "lift.safetensors"
    meta = read_json(Path(directory) / "lift.json")
    if not isinstance(meta, dict) or meta.get("format") != LIFT_FORMAT:
        raise input_error(Path(directory) / "lift.json", f"not a {LIFT_FORMAT} file", "rerun `sadgs semantic`")
    try:
        tensors = load_file(str(path))
    except (SafetensorError, OSError, FileNotFoundError) as exc:
        raise input_error(path, f"unreadable lifted field ({exc})", "rerun `sadgs semantic`") from None
    objects, weights = tensors.get("objects"), tensors.get("weights")
    if objects is None or weights is None or objects.shape != weights.shape or objects.shape[0] != n_gaussians \
            or int(objects.max()) >= width:
        raise input_error(path, f"does not fit the geometry's {n_gaussians} Gaussians and φ's {width} rows",
                          "rerun `sadgs semantic`")
    return dense(objects, weights, width)


def lift(data: SemanticData, checkpoint: dict[str, Any] | None = None, on_step: StepHook | None = None,
         progress: bool = True) -> dict[str, Any]:
    """Compute the lifted field of a run's `data` (resuming from `checkpoint`'s contents) and write every
    output; returns metrics.json's content plus `outputs`."""
    from sadgs.semantic.plots import plot_gsfl

    scfg = data.scfg
    started = time.perf_counter()
    state = LiftState(data, scfg, lift_vectors(data))
    out_dir = data.run.stage_dir("semantic")
    checkpoint_path = out_dir / "checkpoint.pt"
    if checkpoint is not None:
        state.restore(checkpoint, checkpoint_path)
    print(f"semantic: lifting {len(data.track_ids)} objects onto {len(data.gaussians)} Gaussians from "
          f"{len(data.views)} views, {state.rounds} GSFL rounds")
    run_training(state, desc="semantic (lift)", total=state.total, checkpoint_path=checkpoint_path,
                 checkpoint_every=scfg.checkpoint_every, on_step=on_step, progress=progress)
    state.save_checkpoint(checkpoint_path)
    outputs = write_lift(out_dir, state, data.anchor_set.encoder)
    rows = state.rows
    metrics: dict[str, Any] = {
        "method": "lift", "targets": "anchor", "gsfl": state.rounds > 0, "rounds": state.rounds,
        "iterations": state.total, "tracks": data.track_ids, "unanchored_mask_ids": data.label_maps.unanchored_ids,
        "ignored_anchor_ids": data.label_maps.unused_ids, "objects_per_gaussian": int(state.objects.shape[1]),
        "mask_agreement": mask_agreement(state), "train_seconds": round(state.train_seconds, 3),
        "ms_per_view": round(1000 * state.train_seconds / max(state.total, 1), 3),
    }
    if rows:
        write_text(out_dir / "gsfl_rounds.csv", ",".join(ROUND_COLUMNS) + "\n"
                   + "".join(f"{r},{v},{t:.5f},{c:.6f},{u:.6f},{fx},{br}\n" for r, v, t, c, u, fx, br in rows))
        # the per-iteration figure of the distilled field, one "iteration" per view of each round
        plot_gsfl(out_dir / "gsfl.png", [GSFLRow(i, r.view, 1, r.tau_conf, r.mean_consistency, r.update_rate, r.fixed,
                                                 r.broken) for i, r in enumerate(rows)], 0)
        outputs += [out_dir / "gsfl_rounds.csv", out_dir / "gsfl.png"]
        last = [r for r in rows if r.round == state.rounds]
        metrics["gsfl_final_mean_consistency"] = float(np.nanmean([r.mean_consistency for r in last]))
        metrics["gsfl_final_update_rate"] = float(np.mean([r.update_rate for r in last]))
        if state.truth.frames:
            write_json(out_dir / "gsfl_truth.json", state.truth.as_dict())
            write_text(out_dir / "gsfl_truth.csv", state.truth.csv())
            outputs += [out_dir / "gsfl_truth.json", out_dir / "gsfl_truth.csv"]
            metrics["gsfl_truth"] = state.truth.total().as_dict()
    metrics.update(device=str(data.device), backend=data.runtime.backend,
                   seconds=round(time.perf_counter() - started, 3))
    write_json(out_dir / "metrics.json", metrics)
    outputs.append(out_dir / "metrics.json")
    metrics["outputs"] = outputs
    return metrics
