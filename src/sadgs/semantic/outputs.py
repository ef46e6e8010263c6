"""What the semantic stage leaves in RUN/semantic: the trained features and head, the loss and GSFL logs and
figures, GSFL against ground truth (where the scene has it) and metrics.json."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import torch

from sadgs.io import write_json, write_text
from sadgs.semantic.data import SemanticData
from sadgs.semantic.gsfl import DIAGNOSTIC_COLUMNS, GeoSemanticFeedback
from sadgs.semantic.state import TrainingState
from sadgs.semantic.truth import TruthReport, count_truth


@torch.no_grad()
def final_truth_pass(data: SemanticData, state: TrainingState, feedback: GeoSemanticFeedback) -> TruthReport | None:
    """GSFL's refinement of every training view with the final field, anchors and τ_conf, against ground truth."""
    last = state.scfg.iterations - 1
    if data.instance_of_label is None or not feedback.schedule.active(last):
        return None
    report = TruthReport()
    for view in data.views:
        rendered, depth = data.render(view, state.features)
        result = feedback.refine(state.head(rendered[view.foreground]), view.labels, depth, view.foreground, last,
                                 view.focal, state.sampled_background(view, rendered))
        report.frames[view.camera.name] = count_truth(
            view.labels.cpu().numpy(), result.labels.cpu().numpy(), view.true_ids, data.instance_of_label, result.refinement
        )
    return report


def write_outputs(data: SemanticData, state: TrainingState, out_dir: Path) -> dict[str, Any]:
    """Write every output of a finished training into `out_dir`; returns metrics.json's content plus `outputs`."""
    from sadgs.gaussians.ply import save_ply
    from sadgs.semantic.head import save_head
    from sadgs.semantic.plots import plot_gsfl, plot_loss

    scfg = state.scfg
    outputs: list[Path] = []
    g = dataclasses.replace(data.gaussians.to("cpu"), features=state.features.detach().cpu())
    save_ply(out_dir / "point_cloud.ply", g)
    save_head(state.head, out_dir, encoder=data.anchor_set.encoder)
    outputs += [out_dir / "point_cloud.ply", out_dir / "head.safetensors", out_dir / "head.json"]
    write_text(out_dir / "loss.csv", "step,view,loss\n" + "".join(f"{s},{v},{l:.6f}\n" for s, v, l in state.loss_rows))
    plot_loss(out_dir / "loss.png", [r.step for r in state.loss_rows], [r.loss for r in state.loss_rows])
    outputs += [out_dir / "loss.csv", out_dir / "loss.png"]
    n = len(state.loss_rows)
    tail = [r.loss for r in state.loss_rows[-max(1, n // 10) :]]
    head_ = [r.loss for r in state.loss_rows[: max(1, n // 10)]]
    metrics: dict[str, Any] = {
        "iterations": scfg.iterations,
        "targets": scfg.targets,
        "gsfl": state.feedback is not None,
        "tracks": data.track_ids,
        "unanchored_mask_ids": data.label_maps.unanchored_ids,
        "ignored_anchor_ids": data.label_maps.unused_ids,
        "loss_first_tenth": float(np.mean(head_)) if n else None,
        "loss_last_tenth": float(np.mean(tail)) if n else None,
        "train_seconds": round(state.train_seconds, 3),
        "ms_per_iteration": round(1000 * state.train_seconds / max(n, 1), 3),
        "anchor_drift_min_cos": float(
            torch.nn.functional.cosine_similarity(state.anchors, data.initial_anchors, dim=-1).min()
        ),
    }
    feedback = state.feedback
    if feedback is not None:
        rows = feedback.rows
        write_text(
            out_dir / "gsfl.csv",
            ",".join(DIAGNOSTIC_COLUMNS) + "\n"
            + "".join(f"{s},{v},{a},{t:.5f},{c:.6f},{u:.6f},{fx},{br}\n" for s, v, a, t, c, u, fx, br in rows),
        )
        plot_gsfl(out_dir / "gsfl.png", rows, feedback.schedule.warmup)
        outputs += [out_dir / "gsfl.csv", out_dir / "gsfl.png"]
        active = [r for r in rows if r.active]
        last = active[-max(1, len(active) // 10) :] if active else []
        metrics["gsfl_warmup"] = feedback.schedule.warmup
        metrics["gsfl_anchor_every"] = feedback.schedule.anchor_every
        metrics["gsfl_anchor_updates"] = feedback.anchor_updates
        metrics["gsfl_depth_term"] = scfg.gsfl.depth_term
        metrics["gsfl_final_mean_consistency"] = float(np.nanmean([r.mean_consistency for r in last])) if last else None
        metrics["gsfl_final_update_rate"] = float(np.mean([r.update_rate for r in last])) if last else None
        metrics["gsfl_mean_update_rate"] = float(np.mean([r.update_rate for r in active])) if active else None
        report = final_truth_pass(data, state, feedback)
        if report is not None:
            write_json(out_dir / "gsfl_truth.json", report.as_dict())
            write_text(out_dir / "gsfl_truth.csv", report.csv())
            outputs += [out_dir / "gsfl_truth.json", out_dir / "gsfl_truth.csv"]
            metrics["gsfl_truth"] = report.total().as_dict()
    metrics.update(device=str(data.device), backend=data.runtime.backend)
    write_json(out_dir / "metrics.json", metrics)
    outputs.append(out_dir / "metrics.json")
    metrics["outputs"] = outputs
    return metrics
