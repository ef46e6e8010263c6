"""`sadgs geometry DATA --out RUN`: train the RGB Gaussian field (light at import; the work is in `stage`)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated

import tyro

from sadgs.config import DataConfig, GeometryConfig, PresetName


@dataclass
class GeometryCommand:
    """Train 3D Gaussian Splatting on a scene's photos into RUN/geometry (point_cloud.ply, checkpoint.pt,
    metrics.json, renders/, training_curve.png)."""

    scene: tyro.conf.Positional[Annotated[Path, tyro.conf.arg(metavar="DATA")]]
    """Scene folder (COLMAP, LLFF or transforms.json)."""
    out: Path = Path("run")
    """Run folder to write."""
    resume: bool = False
    """Continue the interrupted run in --out from its checkpoint (with the settings stored there)."""
    preset: PresetName = "paper"
    """`paper` (30k iterations, the 3DGS defaults) or `demo` (small and fast, for the embedded scene)."""
    data: DataConfig = field(default_factory=DataConfig)
    geometry: GeometryConfig = field(default_factory=GeometryConfig)

    def run(self) -> int:
        from sadgs.geometry.stage import run_geometry

        metrics = run_geometry(self.scene, self.out, self.data, self.geometry, resume=self.resume,
                               preset_name=self.preset)
        ssim_text = f"{metrics['ssim']:.4f}" if metrics["ssim"] is not None else "n/a"
        psnr_text = f"{metrics['psnr']:.2f} dB" if metrics["psnr"] is not None else "n/a (no test views)"
        print(f"geometry: {metrics['n_gaussians']} Gaussians after {metrics['iterations']} iterations; "
              f"test PSNR {psnr_text}, SSIM {ssim_text} → {self.out / 'geometry'}")
        return 0
