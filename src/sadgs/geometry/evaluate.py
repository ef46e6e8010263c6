"""Held-out evaluation (PSNR, SSIM, LPIPS when available), render|truth PNGs and the training curve."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from sadgs.geometry.images import ImageCache
from sadgs.geometry.metrics import lpips_scorer, psnr, ssim
from sadgs.geometry.trainer import GeometryTrainer
from sadgs.io import atomic_path
from sadgs.scene.types import Camera


def _save_png(path: Path, image: np.ndarray) -> None:
    from PIL import Image

    with atomic_path(path) as tmp:
        Image.fromarray(image).save(tmp, format="PNG")


def _to_uint8(image: torch.Tensor) -> np.ndarray:
    return (image.clamp(0, 1).cpu().numpy() * 255 + 0.5).astype(np.uint8)


def evaluate_views(trainer: GeometryTrainer, cameras: list[Camera], max_cache_gb: float,
                   renders_dir: Path | None) -> dict[str, Any]:
    """Mean PSNR/SSIM (and LPIPS) over `cameras`, per-view figures, and `renders_dir/<stem>.png` showing
    render | ground truth side by side."""
    if not cameras:
        return {"psnr": None, "ssim": None, "lpips": "skipped: no test views", "n_views": 0, "views": []}
    truths = ImageCache(cameras, max_cache_gb, trainer.scene.root, desc="test images")
    lpips_fn, lpips_note = lpips_scorer()
    views = []
    for j, (cam, render) in enumerate(zip(cameras, trainer.render_views(cameras))):
        truth = truths[j].to(render.device)
        row = {"name": cam.name, "psnr": psnr(render, truth), "ssim": float(ssim(render, truth).item())}
        if lpips_fn is not None:
            row["lpips"] = lpips_fn(render, truth)
        views.append(row)
        if renders_dir is not None:
            side = torch.cat([render, truth], dim=1)
            _save_png(renders_dir / f"{Path(cam.name).stem}.png", _to_uint8(side))
    result: dict[str, Any] = {
        "psnr": float(np.mean([v["psnr"] for v in views])),
        "ssim": float(np.mean([v["ssim"] for v in views])),
        "lpips": float(np.mean([v["lpips"] for v in views])) if lpips_fn is not None else lpips_note,
        "n_views": len(views),
        "views": views,
    }
    return result


def plot_training_curve(history: list[dict[str, float]], path: Path) -> None:
    """Loss, training-view PSNR and the number of Gaussians against the iteration."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = [h["step"] for h in history]
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    for ax, key, label in zip(axes, ("loss", "psnr", "n_gaussians"),
                              ("loss (0.8·L1 + 0.2·D-SSIM)", "train PSNR (dB)", "Gaussians")):
        ax.plot(steps, [h[key] for h in history], lw=1.2)
        ax.set_xlabel("iteration")
        ax.set_title(label)
        ax.grid(alpha=0.3)
    axes[0].set_yscale("log")
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=100, format="png")
    plt.close(fig)
