"""Figures of the semantic stage: the loss curve and the GSFL convergence figure (paper Fig. gsfl-convergence)."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from sadgs.io import write_figure
from sadgs.semantic.gsfl import GSFLRow


def running_mean(values: Sequence[float], window: int) -> np.ndarray:
    """Trailing mean over `window` iterations (one view per iteration makes raw curves jumpy); NaNs skipped."""
    x = np.asarray(values, dtype=np.float64)
    if window <= 1 or x.size == 0:
        return x
    valid = np.isfinite(x)
    sums = np.cumsum(np.where(valid, x, 0.0))
    counts = np.cumsum(valid)
    lo = np.maximum(np.arange(x.size) - window, -1)
    s = sums - np.where(lo >= 0, sums[np.maximum(lo, 0)], 0.0)
    c = counts - np.where(lo >= 0, counts[np.maximum(lo, 0)], 0)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(c > 0, s / np.maximum(c, 1), np.nan)


def _window(n: int) -> int:
    return max(1, n // 50)


def _save(fig, path: Path) -> None:
    write_figure(path, fig, dpi=110)


def plot_loss(path: Path, steps: Sequence[int], losses: Sequence[float]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.plot(steps, losses, color="0.8", lw=0.6, label="per view")
    ax.plot(steps, running_mean(losses, _window(len(losses))), color="C0", lw=1.5, label="running mean")
    ax.set_xlabel("semantic iteration")
    ax.set_ylabel(r"$\mathcal{L}_{sad}$")
    ax.set_title("Semantic anchor distillation loss")
    ax.legend()
    fig.tight_layout()
    _save(fig, path)


def plot_gsfl(path: Path, rows: Sequence[GSFLRow], warmup: int) -> None:
    """Mean consistency C and the update rate per iteration, τ_conf, and the activation step."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = [r.step for r in rows]
    window = _window(len(rows))
    fig, ax = plt.subplots(figsize=(6.5, 3.8))
    ax.plot(steps, running_mean([r.mean_consistency for r in rows], window), color="C0", label="mean C (foreground)")
    ax.plot(steps, [r.tau_conf for r in rows], color="C0", ls="--", lw=1, label=r"$\tau_{conf}$")
    ax.set_xlabel("semantic iteration")
    ax.set_ylabel("consistency C")
    ax.set_ylim(0, 1)
    ax.axvline(warmup, color="0.5", ls=":", lw=1)
    right = ax.twinx()
    right.plot(steps, running_mean([r.update_rate for r in rows], window), color="C3", label="update rate")
    right.set_ylabel("update rate (fraction of foreground relabelled)", color="C3")
    right.set_ylim(bottom=0)
    lines = ax.get_lines()[:2] + right.get_lines()
    ax.legend(lines, [line.get_label() for line in lines], loc="center right", fontsize=8)
    ax.set_title("GSFL convergence (dotted: activation)")
    fig.tight_layout()
    _save(fig, path)
