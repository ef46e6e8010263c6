"""The semantic stage: `sadgs semantic RUN` trains the run's semantic field with frozen geometry and records it.

The parts: `data` (geometry, views, tracker labels, targets), `trainer` (the loop, GSFL's calls, the
checkpoint), `outputs` (what RUN/semantic holds), `gsfl` (the feedback loop).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, Callable

from sadgs.config import SemanticConfig, settings_to_resume
from sadgs.errors import SadgsError, input_error
from sadgs.run_folder import RunFolder
from sadgs.runtime import Runtime, start_runtime
from sadgs.semantic.data import SemanticData
from sadgs.semantic.lift import lift
from sadgs.semantic.state import read_checkpoint
from sadgs.semantic.trainer import SemanticTrainer


def run_semantic(
    run_dir: Path,
    semantic: SemanticConfig,
    runtime: Runtime | None = None,
    *,
    resume: bool = False,
    on_step: Callable[[int], None] | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """`sadgs semantic RUN`: train the run's semantic field and record the stage.

    `resume=True` continues from `RUN/semantic/checkpoint.pt` with the settings stored in it (differing
    command-line settings are named and ignored), as the geometry stage does. Without `runtime`, the run's
    recorded runtime section is resolved.
    """
    if semantic.iterations <= 0:
        raise SadgsError(f"--semantic.iterations must be positive, got {semantic.iterations}")
    for name in ("depth_lambda", "relative_depth_lambda"):
        if getattr(semantic.gsfl, name) < 0:
            raise SadgsError(f"--semantic.gsfl.{name.replace('_', '-')} must be >= 0 (a factor exp(−λ·edge) ≤ 1), "
                             f"got {getattr(semantic.gsfl, name)}")
    if semantic.gsfl.anchor_every is not None and semantic.gsfl.anchor_every < 1:
        raise SadgsError(f"--semantic.gsfl.anchor-every must be at least 1 iteration, got {semantic.gsfl.anchor_every} "
                         "(or leave it unset for --semantic.gsfl.anchor-every-fraction)")
    if semantic.gsfl.rounds < 0 or semantic.lift_objects < 1:
        raise SadgsError(f"--semantic.gsfl.rounds {semantic.gsfl.rounds} must be >= 0 and --semantic.lift-objects "
                         f"{semantic.lift_objects} >= 1")
    if semantic.gsfl.adaptive_without and semantic.gsfl.gates != "adaptive":
        raise SadgsError(f"--semantic.gsfl.adaptive-without {' '.join(semantic.gsfl.adaptive_without)} applies to "
                         "--semantic.gsfl.gates adaptive only; add that, or drop --semantic.gsfl.adaptive-without")
    if not 0 < semantic.gsfl.silhouette_angle < 90:
        raise SadgsError(f"--semantic.gsfl.silhouette-angle must be between 0 and 90 degrees, got "
                         f"{semantic.gsfl.silhouette_angle}")
    if not 0 < semantic.gsfl.anchor_every_fraction <= 1:
        raise SadgsError(f"--semantic.gsfl.anchor-every-fraction must be in (0, 1], got {semantic.gsfl.anchor_every_fraction}")
    run = RunFolder(run_dir)
    if not run.root.is_dir():
        raise input_error(run.root, "run folder not found", "create it with `sadgs geometry DATA --out RUN`")
    checkpoint_path = run.root / "semantic" / "checkpoint.pt"
    checkpoint = None
    if resume:
        checkpoint = read_checkpoint(checkpoint_path)
        (semantic,) = settings_to_resume([("semantic", semantic, checkpoint["semantic"])], checkpoint_path)
    else:
        run.refuse_unfinished("semantic", checkpoint_path, "delete RUN/semantic to start over")
    cfg = dataclasses.replace(run.load_config(), semantic=semantic)
    runtime = runtime or start_runtime(cfg.runtime)
    if semantic.method == "lift":
        data = SemanticData(run, cfg, runtime)  # its one-line errors come before the stage is marked running
        work = lambda: lift(data, checkpoint, on_step=on_step, progress=progress)  # noqa: E731
    else:
        trainer = SemanticTrainer(run, cfg, runtime)
        work = lambda: trainer.train(checkpoint, on_step=on_step, progress=progress)  # noqa: E731
    with run.stage("semantic") as record:
        run.save_config(cfg)
        metrics = work()
        for path in metrics.pop("outputs"):
            record.output(path)
        record.metrics.update({k: v for k, v in metrics.items() if not isinstance(v, (list, dict))})
    return metrics
