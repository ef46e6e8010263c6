"""Held-out evaluation (PSNR, SSIM, LPIPS when available), render|truth PNGs and the training curve."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, Protocol

import numpy as np
import torch

from sadgs.gaussians.model import Gaussians
from sadgs.geometry.images import ImageCache
from sadgs.geometry.metrics import lpips_scorer, psnr, ssim
from sadgs.io import atomic_path, write_figure
from sadgs.runtime import Runtime
from sadgs.scene.types import Camera, Scene


class ViewSource(Protocol):
    """What `evaluate_views` renders from: a `GeometryTrainer` (its current Gaussians) or `FixedGaussians`."""

    scene: Scene

    def render_views(self, cameras: list[Camera]) -> Iterator[torch.Tensor]:
        """(H, W, 3) renders in [0, 1], one per camera."""
        ...


@dataclass
class FixedGaussians:
    """Gaussians that are not trained here (an imported splat), rendered as the trainer renders its test
    views: every SH band they have, on the configured background, with the runtime's backend."""

    scene: Scene
    gaussians: Gaussians
    runtime: Runtime
    background: tuple[float, float, float]

    @torch.no_grad()
    def render_views(self, cameras: list[Camera]) -> Iterator[torch.Tensor]:
        from sadgs.render import render_gaussians

        g = self.gaussians.to(self.runtime.device)
        for cam in cameras:  # one at a time: the cameras of a capture may differ in size
            out = render_gaussians(g, [cam], background=self.background, backend=self.runtime.backend)
            yield out.colors[0].clamp(0, 1)


def _save_png(path: Path, image: np.ndarray) -> None:
    from PIL import Image

    with atomic_path(path) as tmp:
        Image.fromarray(image).save(tmp, format="PNG")


def _to_uint8(image: torch.Tensor) -> np.ndarray:
    return (image.clamp(0, 1).cpu().numpy() * 255 + 0.5).astype(np.uint8)


def evaluate_views(source: ViewSource, cameras: list[Camera], max_cache_gb: float,
                   renders_dir: Path | None) -> dict[str, Any]:
    """Mean PSNR/SSIM (and LPIPS) over `cameras`, per-view figures, and `renders_dir/<stem>.png` showing
    render | ground truth side by side."""
    if not cameras:
        return {"psnr": None, "ssim": None, "lpips": "skipped: no test views", "n_views": 0, "views": []}
    truths = ImageCache(cameras, max_cache_gb, source.scene.root, desc="test images")
    lpips_fn, lpips_note = lpips_scorer()
    views = []
    for j, (cam, render) in enumerate(zip(cameras, source.render_views(cameras))):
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
    write_figure(path, fig, dpi=100)
