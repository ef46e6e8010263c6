"""`SemanticTrainer`: trains (or resumes) a run's distilled semantic field, one `state.TrainingState` iteration
per step of the shared training loop, then writes its outputs (`outputs.write_outputs`).
"""

from __future__ import annotations

from typing import Any

from sadgs.config import PipelineConfig
from sadgs.run_folder import RunFolder
from sadgs.runtime import Runtime
from sadgs.semantic.data import SemanticData
from sadgs.semantic.outputs import write_outputs
from sadgs.semantic.state import TrainingState
from sadgs.training import StepHook, run_training


class SemanticTrainer:
    """Trains (or resumes) a run's semantic field on its `SemanticData`."""

    def __init__(self, run: RunFolder, cfg: PipelineConfig, runtime: Runtime) -> None:
        self.run = run
        self.scfg = cfg.semantic
        self.data = SemanticData(run, cfg, runtime)
        self.gsfl_on = self.scfg.gsfl.enabled and self.scfg.targets == "anchor"

    def train(self, checkpoint: dict[str, Any] | None = None, on_step: StepHook | None = None,
              progress: bool = True) -> dict[str, Any]:
        """Train from scratch, or from a checkpoint's contents; `on_step(step)` runs after each iteration
        (a KeyboardInterrupt raised there behaves like Ctrl-C: checkpoint, then propagate). Returns the
        metrics of `outputs.write_outputs`."""
        scfg = self.scfg
        out_dir = self.run.stage_dir("semantic")
        checkpoint_path = out_dir / "checkpoint.pt"
        state = TrainingState(self.data, scfg, self.gsfl_on)
        if checkpoint is not None:
            state.restore(checkpoint, checkpoint_path)
        if state.feedback is not None:
            schedule = state.feedback.schedule
            print(f"semantic: GSFL from iteration {schedule.warmup}, τ_conf {schedule.tau_start:.2f} → {schedule.tau_end:.2f} "
                  f"over {schedule.ramp}; {state.feedback.anchor_updates} anchor EMA updates (every {schedule.anchor_every})")
        run_training(state, desc="semantic", total=scfg.iterations, checkpoint_path=checkpoint_path,
                     checkpoint_every=scfg.checkpoint_every, on_step=on_step, progress=progress)
        state.save_checkpoint(checkpoint_path)
        return write_outputs(self.data, state, out_dir)
