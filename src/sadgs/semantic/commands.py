"""`sadgs semantic RUN`: train the semantic field of a run whose geometry and priors are complete."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated

import tyro

from sadgs.config import RuntimeConfig, SemanticConfig


@dataclass
class SemanticCommand:
    """Distil the consensus anchors into per-Gaussian features with frozen geometry (SAD + GSFL). Starts from
    the run's recorded semantic settings (its preset's); flags given here override them."""

    run_dir: Annotated[Path, tyro.conf.Positional, tyro.conf.arg(metavar="RUN")]
    """Run folder whose geometry and priors stages are complete."""
    resume: bool = False
    """Continue from RUN/semantic/checkpoint.pt (with the settings stored there)."""
    runtime: RuntimeConfig = field(default_factory=RuntimeConfig)
    semantic: SemanticConfig = field(default_factory=SemanticConfig)

    def run(self) -> int:
        from sadgs.runtime import start_runtime
        from sadgs.semantic.stage import run_semantic

        metrics = run_semantic(self.run_dir, self.semantic, start_runtime(self.runtime), resume=self.resume)
        if metrics.get("method") == "lift":
            summary = (f"semantic: lifted in {metrics['train_seconds']:.1f} s ({metrics['rounds']} GSFL rounds), "
                       f"{100 * metrics['mask_agreement']:.1f}% of the labelled training pixels agree with the masks")
        else:
            summary = f"semantic: {metrics['iterations']} iterations, loss {metrics['loss_first_tenth']:.4f} → {metrics['loss_last_tenth']:.4f}"
        if metrics.get("gsfl_truth"):
            t = metrics["gsfl_truth"]
            summary += f"; GSFL fixed {t['fixed']}/{t['wrong']} wrong tracker pixels, broke {t['broken']}/{t['right']}"
        print(summary)
        print(f"outputs in {self.run_dir / 'semantic'}")
        return 0
