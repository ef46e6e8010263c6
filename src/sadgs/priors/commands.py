"""`sadgs priors DATA --out RUN`: tracked masks, descriptions and anchors of a capture into a run folder."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated

import tyro

from sadgs.config import AnchorConfig, DataConfig, PresetName, PriorsConfig, RuntimeConfig, TextEncoderConfig


@dataclass
class PriorsCommand:
    """Build the 2D priors: masks (SAM2/SAM or imported tracks), VLM descriptions, consensus anchors. Every
    spec, file and server is checked before any model loads."""

    scene: Annotated[Path, tyro.conf.Positional, tyro.conf.arg(metavar="DATA")]
    """Capture folder (COLMAP, LLFF or transforms.json)."""
    out: Path
    """Run folder; writes RUN/priors/ (an existing run's recorded config is the starting point)."""
    preset: PresetName = "paper"
    """Starting values of a new run: `paper`, `offline` or `demo` (see `sadgs run --help`)."""
    runtime: RuntimeConfig = field(default_factory=RuntimeConfig)
    data: DataConfig = field(default_factory=DataConfig)
    priors: PriorsConfig = field(default_factory=PriorsConfig)
    text_encoder: TextEncoderConfig = field(default_factory=TextEncoderConfig)
    anchors: AnchorConfig = field(default_factory=AnchorConfig)

    def run(self) -> int:
        import dataclasses

        from sadgs.config import differences, preset, with_sections
        from sadgs.errors import SadgsError
        from sadgs.priors.stage import preflight_priors, run_priors
        from sadgs.run_folder import RunFolder
        from sadgs.runtime import start_runtime
        from sadgs.scene import load_scene

        run = RunFolder(self.out)
        run.check_scene(self.scene)
        recorded = run.load_config() if run.has_config() else None
        if recorded is not None and run.is_complete("geometry") and self.data != recorded.data:
            raise SadgsError(f"{run.root}: the masks must be at the resolution the geometry was trained at "
                             f"({'; '.join(differences(recorded.data, self.data, 'data'))}): drop those --data flags")
        cfg = with_sections(recorded or preset(self.preset), self)
        runtime = start_runtime(cfg.runtime)
        cfg = dataclasses.replace(cfg, priors=preflight_priors(cfg.priors, load_scene(self.scene, cfg.data), cfg.text_encoder))
        run.save_config(cfg)
        if not run.manifest().get("data"):
            run.set_data(self.scene)
        metrics = run_priors(self.scene, run, cfg, runtime)
        print(
            f"priors: {metrics['tracks']} tracks, {metrics['described_tracks']} described "
            f"({metrics['descriptions']} descriptions, {metrics['rejected_answers']} rejected) → {run.root / 'priors'}"
        )
        return 0
