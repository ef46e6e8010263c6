"""`sadgs geometry DATA --out RUN`: train the RGB Gaussian field (light at import; the work is in `stage`)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated

import tyro

from sadgs.config import DataConfig, GeometryConfig, PresetName, RuntimeConfig


@dataclass
class GeometryCommand:
    """Train 3D Gaussian Splatting on a capture's photos into RUN/geometry (point_cloud.ply, checkpoint.pt,
    metrics.json, renders/, training_curve.png), or import a trained splat with --geometry.from-ply."""

    scene: Annotated[Path, tyro.conf.Positional, tyro.conf.arg(metavar="DATA")]
    """Capture folder (COLMAP, LLFF or transforms.json)."""
    out: Path
    """Run folder to write (an existing run's recorded config is the starting point)."""
    resume: bool = False
    """Continue the interrupted run in --out from its checkpoint (with the settings stored there)."""
    preset: PresetName = "paper"
    """Starting values of a new run: `paper` and `offline` (30k iterations, the 3DGS defaults) or `demo` (small and fast)."""
    runtime: RuntimeConfig = field(default_factory=RuntimeConfig)
    data: DataConfig = field(default_factory=DataConfig)
    geometry: GeometryConfig = field(default_factory=GeometryConfig)

    def run(self) -> int:
        from sadgs.geometry.stage import run_geometry
        from sadgs.run_folder import RunFolder
        from sadgs.runtime import start_runtime

        run = RunFolder(self.out)
        cfg = run.stage_config(self.scene, self, self.preset)
        runtime = start_runtime(cfg.runtime)
        print(f"sadgs geometry: {runtime.describe()}")
        metrics = run_geometry(self.scene, self.out, cfg, runtime, resume=self.resume)
        ssim_text = f"{metrics['ssim']:.4f}" if metrics["ssim"] is not None else "n/a"
        psnr_text = f"{metrics['psnr']:.2f} dB" if metrics["psnr"] is not None else "n/a (no test views)"
        made = (f"imported from {metrics['imported_from']['path']}" if metrics.get("imported_from")
                else f"after {metrics['iterations']} iterations")
        print(f"geometry: {metrics['n_gaussians']} Gaussians {made}; test PSNR {psnr_text}, SSIM {ssim_text} "
              f"→ {self.out / 'geometry'}")
        return 0
