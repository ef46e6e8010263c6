"""The geometry stage end to end: scene → trained Gaussians, checkpoint, metrics and figures in RUN/geometry."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, Optional

from sadgs.config import PipelineConfig, settings_to_resume
from sadgs.io import write_json
from sadgs.run_folder import RunFolder
from sadgs.runtime import Runtime

STAGE = "geometry"


def run_geometry(data: Path, out: Path, pipeline: PipelineConfig, runtime: Runtime, *, resume: bool = False,
                 on_step: Optional[Any] = None, progress: bool = True) -> dict[str, Any]:
    """Train (or resume) the RGB Gaussian field of the scene at `data` into `out/geometry`; return metrics.

    `pipeline` is the run's whole config (its data and geometry sections drive this stage; it is recorded
    as the run's config.json), `runtime` the resolved device and backend.

    KeyboardInterrupt (Ctrl-C, or raised by `on_step`) writes `checkpoint.pt`, marks the stage interrupted
    and propagates; `resume=True` continues from that checkpoint with the configuration stored in it.

    With `pipeline.geometry.from_ply` set, the splat in that file is imported instead of training one
    (`sadgs.geometry.import_ply`): checked against the capture, no checkpoint, never resumable.
    """
    from sadgs.gaussians.ply import save_ply
    from sadgs.geometry.evaluate import evaluate_views, plot_training_curve
    from sadgs.geometry.trainer import GeometryTrainer, load_checkpoint
    from sadgs.scene import load_scene

    run = RunFolder(out)
    cfg, data_cfg = pipeline.geometry, pipeline.data
    if cfg.from_ply is not None:
        from sadgs.geometry.import_ply import import_geometry

        return import_geometry(cfg.from_ply, data, run, pipeline, runtime, resume=resume)
    stage_dir = run.root / STAGE
    checkpoint_path = stage_dir / "checkpoint.pt"
    state = None
    if resume:
        state = load_checkpoint(checkpoint_path)
        cfg, data_cfg = settings_to_resume([("geometry", cfg, state["geometry_config"]), ("data", data_cfg, state["data_config"])],
                                           checkpoint_path)
    else:
        run.refuse_unfinished(STAGE, checkpoint_path, "delete the folder to start over")

    scene = load_scene(Path(data), data_cfg)
    run.set_data(data)
    run.save_config(dataclasses.replace(pipeline, data=data_cfg, geometry=cfg))

    with run.stage(STAGE) as rec:
        trainer = GeometryTrainer(scene, cfg, data_cfg, runtime, points_run=run, progress=progress)
        if state is not None:
            trainer.load_state_dict(state, checkpoint_path)
        trainer.train(checkpoint_path=checkpoint_path, on_step=on_step, progress=progress)
        trainer.save_checkpoint(checkpoint_path)
        rec.output(checkpoint_path)

        ply_path = stage_dir / "point_cloud.ply"
        save_ply(ply_path, trainer.gaussians().to("cpu"))
        rec.output(ply_path)

        evaluation = evaluate_views(trainer, scene.test_cameras, data_cfg.max_cache_gb, stage_dir / "renders")
        curve_path = stage_dir / "training_curve.png"
        plot_training_curve(trainer.history, curve_path)
        rec.output(curve_path)

        metrics = {
            "psnr": evaluation["psnr"],
            "ssim": evaluation["ssim"],
            "lpips": evaluation["lpips"],
            "n_test_views": evaluation["n_views"],
            "n_gaussians": len(trainer),
            "iterations": trainer.step,
            "train_seconds": round(trainer.train_seconds, 3),
            "it_per_s": round(trainer.step / trainer.train_seconds, 3) if trainer.train_seconds > 0 else None,
            "backend": trainer.backend_used,
            "device": str(runtime.device),
            "resolution": [scene.cameras[0].width, scene.cameras[0].height],
            "init": trainer.init_report,
            "views": evaluation["views"],
        }
        metrics_path = stage_dir / "metrics.json"
        write_json(metrics_path, metrics)
        rec.output(metrics_path)
        rec.metrics.update({k: metrics[k] for k in ("psnr", "ssim", "n_gaussians", "iterations")})
    return metrics
