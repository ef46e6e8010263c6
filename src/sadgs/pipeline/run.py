"""`sadgs run DATA --out RUN`: geometry → priors → semantic → (queries) → (eval), resumable.

Each stage is skipped when the run folder says it is complete (`RunFolder.is_complete`: marked complete and
every recorded output still on disk). A stage left `running` or `interrupted` with a checkpoint (geometry,
semantic) continues from it; any other incomplete stage is redone. The stages are called through their
Python entry points (`run_geometry`, `run_priors`, `run_semantic`, `run_query`, `evaluate_run`).
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Callable, Optional, Sequence

import tyro

from sadgs.config import (
    AnchorConfig,
    DataConfig,
    GeometryConfig,
    PipelineConfig,
    PresetName,
    PriorsConfig,
    QueryConfig,
    SemanticConfig,
    TextEncoderConfig,
    with_sections,
)
from sadgs.evaluation.run_eval import FrameSelection
from sadgs.runs import RunFolder


def _say(message: str) -> None:
    print(f"sadgs run: {message}", flush=True)


def _resumable(run: RunFolder, stage: str) -> bool:
    """An interrupted (or killed) stage whose checkpoint is still there continues instead of starting over."""
    return run.stage_status(stage) in ("running", "interrupted") and (run.root / stage / "checkpoint.pt").is_file()


def check_same_scene(run: RunFolder, data: Path) -> None:
    """A run folder belongs to one scene: refuse to mix another scene's stages into it."""
    from sadgs.errors import input_error

    recorded = run.manifest().get("data")
    if recorded and Path(recorded) != Path(data).resolve():
        raise input_error(run.root, f"this run was made from {recorded}, not {Path(data).resolve()}",
                          "pass the same scene, or another --out for a new run")


STAGE_SECTIONS = {"geometry": ("data", "geometry"), "priors": ("priors", "text_encoder", "anchors"), "semantic": ("semantic",)}
"""The config sections each stage was made with: they stay as recorded while the stage is complete (the masks
and the semantic field must keep the resolution the geometry was trained at, the field its anchors)."""


def prepare_config(run: RunFolder, cfg: PipelineConfig) -> PipelineConfig:
    """The config this invocation runs with: the command line's, except the sections of complete stages."""
    if run.config_path.exists():
        recorded = run.load_config()
        for stage, sections in STAGE_SECTIONS.items():
            if run.is_complete(stage):
                cfg = dataclasses.replace(cfg, **{s: getattr(recorded, s) for s in sections})
    run.save_config(cfg)
    return cfg


def ensure_geometry(run: RunFolder, data: Path, cfg: PipelineConfig, preset_name: str, progress: bool = True) -> None:
    from sadgs.geometry.stage import run_geometry

    run_geometry(data, run.root, cfg.data, cfg.geometry, resume=_resumable(run, "geometry"), preset_name=preset_name,
                 progress=progress)


def ensure_priors(run: RunFolder, data: Path, cfg: PipelineConfig, preset_name: str, progress: bool = True) -> None:
    from sadgs.priors.stage import check_specs, run_priors

    check_specs(cfg.priors)
    run.save_config(dataclasses.replace(run.load_config(), priors=cfg.priors, text_encoder=cfg.text_encoder,
                                        anchors=cfg.anchors))
    run_priors(data, run, run.load_config())


def ensure_semantic(run: RunFolder, data: Path, cfg: PipelineConfig, preset_name: str, progress: bool = True) -> None:
    from sadgs.semantic.stage import run_semantic

    run_semantic(run.root, cfg.semantic, resume=_resumable(run, "semantic"), progress=progress)


def run_queries(run: RunFolder, prompts: Sequence[str], cfg: PipelineConfig) -> None:
    """`sadgs query` for each prompt (relevancy, mask and overlay per test view), recorded as the stage `query`."""
    import contextlib
    import io

    from sadgs.query.commands import query_slug
    from sadgs.query.stage import run_query

    with run.stage("query") as record:
        for prompt in prompts:
            with contextlib.redirect_stdout(io.StringIO()):  # run_query prints one line per view
                run_query(run.root, prompt, (), cfg.query, cfg.text_encoder)
            record.output(run.root / "query" / query_slug(prompt) / "query.json")
        record.metrics["prompts"] = list(prompts)


def queries_complete(run: RunFolder, prompts: Sequence[str]) -> bool:
    return run.is_complete("query") and run.manifest()["stages"]["query"].get("metrics", {}).get("prompts") == list(prompts)


def eval_complete(run: RunFolder, protocol: str, labels: Path, frames: str) -> bool:
    """Complete, and made from the same labels and frame selection (otherwise it is redone)."""
    from sadgs.evaluation.run_eval import eval_stage_name

    name = eval_stage_name(protocol)
    if not run.is_complete(name):
        return False
    metrics = run.manifest()["stages"][name].get("metrics", {})
    return metrics.get("labels") == str(Path(labels).resolve()) and metrics.get("frames_selection") == frames


def run_pipeline(
    data: Path,
    out: Path,
    cfg: PipelineConfig,
    *,
    labels: Optional[Path] = None,
    protocol: str = "lerf-ovs",
    frames: FrameSelection = "all",
    queries: Sequence[str] = (),
    preset_name: str = "paper",
    progress: bool = True,
    stop_after: Optional[str] = None,
) -> dict[str, float]:
    """Run (or resume) every stage of a run folder; returns {stage: seconds} of the stages this call ran.

    `stop_after` ends the pipeline after the named stage (the benchmark shares geometry and priors)."""
    from sadgs.errors import SadgsError, input_error
    from sadgs.evaluation.protocols import get_protocol
    from sadgs.evaluation.run_eval import eval_stage_name, evaluate_run
    from sadgs.pipeline.report import write_run_report

    data, run = Path(data), RunFolder(out)
    if not data.is_dir():
        raise input_error(data, "scene folder not found", "pass a COLMAP, LLFF or transforms.json scene folder")
    if labels is not None:
        get_protocol(protocol)
        if not Path(labels).is_dir():
            raise input_error(labels, "labels folder not found", "pass the folder of frame_*.json (LERF-OVS) or the 3D-OVS scene")
    check_same_scene(run, data)
    cfg = prepare_config(run, cfg)
    steps: list[tuple[str, Callable[[], Any], Callable[[], bool]]] = [
        (name, (lambda fn=fn: fn(run, data, cfg, preset_name, progress)), (lambda name=name: run.is_complete(name)))
        for name, fn in (("geometry", ensure_geometry), ("priors", ensure_priors), ("semantic", ensure_semantic))
    ]
    if queries:
        steps.append(("query", lambda: run_queries(run, queries, cfg), lambda: queries_complete(run, queries)))
    if labels is not None:
        steps.append((eval_stage_name(protocol),
                      lambda: evaluate_run(run.root, protocol, Path(labels), frames, cfg.query, cfg.text_encoder, progress=progress),
                      lambda: eval_complete(run, protocol, Path(labels), frames)))
    if stop_after is not None and stop_after not in [s[0] for s in steps]:
        raise SadgsError(f"unknown stage {stop_after!r} to stop after (stages: {', '.join(s[0] for s in steps)})")
    seconds: dict[str, float] = {}
    for index, (name, work, complete) in enumerate(steps, 1):
        prefix = f"[{index}/{len(steps)}] {name}"
        if complete():
            _say(f"{prefix}: complete, skipped")
        else:
            _say(f"{prefix}: {'resuming' if _resumable(run, name) else 'running'}")
            started = time.perf_counter()
            work()
            seconds[name] = round(time.perf_counter() - started, 2)
            _say(f"{prefix}: done in {seconds[name]:.1f} s")
        if name == stop_after:
            break
    write_run_report(run)
    return seconds


@dataclass
class RunCommand:
    """Run every stage on a scene: geometry → priors → semantic → (queries) → (eval with --labels). Stages whose
    outputs are complete are skipped, so rerunning an interrupted command resumes it."""

    scene: Annotated[Path, tyro.conf.Positional, tyro.conf.arg(metavar="DATA")]
    """Scene folder (COLMAP, LLFF or transforms.json)."""
    out: Path
    """Run folder (created, or resumed when it exists)."""
    labels: Optional[Path] = None
    """Evaluation labels (LERF-OVS frame_*.json folder or 3D-OVS scene); no evaluation without them."""
    protocol: str = "lerf-ovs"
    """Evaluation protocol (with --labels): lerf-ovs, lerf-ovs-v2, mip360-gags, 3d-ovs, 3d-ovs-v2."""
    frames: FrameSelection = "all"
    """Labelled frames to score: all, or those whose camera is a train or test view."""
    queries: tuple[str, ...] = ()
    """Texts to query after training (relevancy maps, masks and overlays of the test views)."""
    preset: PresetName = "paper"
    data: DataConfig = field(default_factory=DataConfig)
    geometry: GeometryConfig = field(default_factory=GeometryConfig)
    priors: PriorsConfig = field(default_factory=PriorsConfig)
    text_encoder: TextEncoderConfig = field(default_factory=TextEncoderConfig)
    anchors: AnchorConfig = field(default_factory=AnchorConfig)
    semantic: SemanticConfig = field(default_factory=SemanticConfig)
    query: QueryConfig = field(default_factory=QueryConfig)

    def pipeline_config(self) -> PipelineConfig:
        return with_sections(PipelineConfig(), self)

    def run(self) -> int:
        run_pipeline(self.scene, self.out, self.pipeline_config(), labels=self.labels, protocol=self.protocol,
                     frames=self.frames, queries=self.queries, preset_name=self.preset)
        print(f"report: {self.out / 'report.md'}")
        return 0
