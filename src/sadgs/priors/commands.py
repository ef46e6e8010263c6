"""`sadgs priors SCENE --out RUN`: tracked masks, descriptions and anchors of a scene into a run folder."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import tyro

from sadgs.config import AnchorConfig, DataConfig, PresetName, PriorsConfig, TextEncoderConfig


@dataclass
class PriorsCommand:
    """Build the 2D priors: masks (SAM2/SAM or imported tracks), VLM descriptions, consensus anchors."""

    scene: tyro.conf.Positional[Path]
    """Scene folder (COLMAP, LLFF or transforms.json)."""
    out: Path
    """Run folder; writes RUN/priors/."""
    preset: PresetName = "paper"
    data: DataConfig = field(default_factory=DataConfig)
    priors: PriorsConfig = field(default_factory=PriorsConfig)
    text_encoder: TextEncoderConfig = field(default_factory=TextEncoderConfig)
    anchors: AnchorConfig = field(default_factory=AnchorConfig)

    def run(self) -> int:
        import dataclasses

        from sadgs.config import preset
        from sadgs.priors.stage import preflight_priors, run_priors
        from sadgs.runs import RunFolder
        from sadgs.runtime import start_runtime
        from sadgs.scene import load_scene

        run = RunFolder(self.out)
        existing = run.config_path.exists()
        cfg = run.load_config() if existing else preset(self.preset)
        # the masks must be at the resolution the geometry trained at: an existing run keeps its data section
        data = cfg.data if existing else self.data
        priors = preflight_priors(self.priors, load_scene(self.scene, data), self.text_encoder)
        cfg = dataclasses.replace(cfg, data=data, priors=priors, text_encoder=self.text_encoder, anchors=self.anchors)
        run.save_config(cfg)
        if not run.manifest().get("data"):
            run.set_data(self.scene)
        metrics = run_priors(self.scene, run, cfg, start_runtime(cfg.runtime))
        print(
            f"priors: {metrics['tracks']} tracks, {metrics['described_tracks']} described "
            f"({metrics['descriptions']} descriptions, {metrics['rejected_answers']} rejected) → {run.root / 'priors'}"
        )
        return 0
