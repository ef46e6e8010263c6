"""`sadgs semantic RUN`: train the semantic field of a run whose geometry and priors are complete."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import tyro

from sadgs.config import PresetName, SemanticConfig


@dataclass
class SemanticCommand:
    """Distil the consensus anchors into per-Gaussian features with frozen geometry (SAD + GSFL)."""

    run_dir: tyro.conf.Positional[Path]
    """Run folder made by `sadgs geometry` and `sadgs priors`."""
    preset: PresetName = "paper"
    semantic: SemanticConfig = field(default_factory=SemanticConfig)
    resume: bool = False
    """Continue from RUN/semantic/checkpoint.pt (same options as the interrupted run)."""

    def run(self) -> int:
        from sadgs.semantic.stage import run_semantic

        metrics = run_semantic(self.run_dir, self.semantic, resume=self.resume)
        summary = f"semantic: {metrics['iterations']} iterations, loss {metrics['loss_first_tenth']:.4f} → {metrics['loss_last_tenth']:.4f}"
        if metrics.get("gsfl_truth"):
            t = metrics["gsfl_truth"]
            summary += f"; GSFL fixed {t['fixed']}/{t['wrong']} wrong tracker pixels, broke {t['broken']}/{t['right']}"
        print(summary)
        print(f"outputs in {self.run_dir / 'semantic'}")
        return 0
