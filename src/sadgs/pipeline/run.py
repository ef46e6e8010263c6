"""`sadgs run DATA --out RUN`: (poses) → geometry → priors → semantic → (queries) → (eval), resumable.

DATA without poses (a folder of photos, or a video) first gets them: the `poses` stage writes the capture
RUN/poses (`sadgs.geometry.poses`), which the later stages and commands on the run read. Each stage is skipped when the run folder says it is complete (`RunFolder.is_complete`: marked complete and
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
    DecodingConfig,
    EvaluationConfig,
    GeometryConfig,
    PipelineConfig,
    PosesConfig,
    PresetName,
    PriorsConfig,
    QueryConfig,
    RuntimeConfig,
    SemanticConfig,
    TextEncoderConfig,
    with_sections,
)
from sadgs.errors import input_error
from sadgs.run_folder import RunFolder
from sadgs.runtime import Runtime

BYTES_PER_GAUSSIAN = 1300
"""Disk per Gaussian over a run: the geometry PLY (59 float32) and its checkpoint with two Adam moments
(3 × 59 float32), the semantic PLY (75 float32) and its checkpoint (3 × 16 float32)."""


def _say(message: str) -> None:
    print(f"sadgs run: {message}", flush=True)


def _resumable(run: RunFolder, stage: str) -> bool:
    """An interrupted (or killed) stage whose checkpoint is still there continues instead of starting over."""
    return run.stage_status(stage) in ("running", "interrupted") and (run.root / stage / "checkpoint.pt").is_file()


STAGE_SECTIONS = {"poses": ("poses",), "geometry": ("data", "geometry"), "priors": ("priors", "text_encoder", "anchors"), "semantic": ("semantic",)}
"""The config sections each stage was made with: they stay as recorded while the stage is complete (the masks
and the semantic field must keep the resolution the geometry was trained at, the field its anchors, every stage
the poses)."""


def run_capture(run: RunFolder, source: Path) -> tuple[bool, Path]:
    """(whether the run finds the poses first, the capture the later stages read): a source without poses
    (photos, a video) is read through the run's poses stage output; another source than the one the poses were
    made from is a one-line error."""
    from sadgs.geometry.frames import needs_poses
    from sadgs.geometry.poses import STAGE as POSES
    from sadgs.geometry.poses import check_source

    if not needs_poses(source):
        return False, Path(source)
    check_source(run, source)
    return True, run.root / POSES


def stage_names(find_poses: bool, queries: bool, cfg: PipelineConfig) -> list[str]:
    """The stages a run goes through, in order (the batch's completeness test walks the same list)."""
    from sadgs.evaluation.run_eval import eval_stage_name
    from sadgs.geometry.poses import STAGE as POSES

    return [*([POSES] if find_poses else []), "geometry", "priors", "semantic", *(["query"] if queries else []),
            *([eval_stage_name(cfg.evaluation.protocol)] if cfg.evaluation.labels is not None else [])]


def prepare_config(run: RunFolder, cfg: PipelineConfig, data: Path) -> PipelineConfig:
    """The config this invocation runs with: the given one, with the sections of complete stages as recorded.

    A complete stage is never silently kept under settings it was not made with: a changed section of a
    complete stage is a one-line error that says how to redo that stage."""
    from sadgs.config import differences
    from sadgs.errors import SadgsError
    from sadgs.priors.preflight import normalized_specs

    if not run.has_config():
        return cfg
    recorded = run.load_config()
    for stage, sections in STAGE_SECTIONS.items():
        if not run.is_complete(stage):
            continue
        given = dataclasses.replace(cfg, priors=normalized_specs(cfg.priors, data)) if stage == "priors" else cfg
        changes = [c for s in sections for c in differences(getattr(recorded, s), getattr(given, s), s)]
        if changes:
            raise SadgsError(f"{run.root}: the {stage} stage is complete and was made with other settings "
                             f"({'; '.join(changes)}): delete {run.root / stage} to redo it with the new ones, "
                             "drop those flags, or pass another --out")
        cfg = dataclasses.replace(cfg, **{s: getattr(recorded, s) for s in sections})
    return cfg


def estimated_run_bytes(scene: Any, cfg: PipelineConfig) -> int:
    """A generous estimate of what a run writes: masks and renders per image, and its Gaussians' files."""
    pixels = sum(c.width * c.height for c in scene.cameras)
    initial = len(scene.points) if scene.points is not None and len(scene.points) else cfg.geometry.init_random_points
    densify = cfg.geometry.densify
    grows = densify.refine_stop_iter > densify.refine_start_iter and cfg.geometry.from_ply is None
    gaussians = max(densify.max_gaussians, initial) if grows else initial
    return 3 * pixels + BYTES_PER_GAUSSIAN * gaussians


def check_free_disk(run: RunFolder, needed: int) -> None:
    import shutil

    from sadgs.errors import input_error

    probe = run.root
    while not probe.exists():
        probe = probe.parent
    free = shutil.disk_usage(probe).free
    if free < needed:
        raise input_error(run.root, f"{free / 2**30:.2f} GiB free on its disk, the run may write up to "
                          f"{needed / 2**30:.2f} GiB", "free some space or pass another --out")


def preflight(data: Path, run: RunFolder, cfg: PipelineConfig, queries: Sequence[str]) -> PipelineConfig:
    """Everything that can be checked before the first stage starts: the capture, an imported PLY, the priors'
    specs and files, the text encoder, the labels, the queries and the free disk. Returns the config with the
    priors' specs resolved to paths (what config.json records)."""
    from sadgs.evaluation.run_eval import check_labels
    from sadgs.priors.stage import preflight_priors
    from sadgs.query.field import check_query
    from sadgs.scene import load_scene

    for text in queries:
        check_query(text)
    scene = load_scene(data, cfg.data)
    if not run.is_complete("geometry"):
        if cfg.geometry.from_ply is not None:
            from sadgs.gaussians.ply import load_ply

            load_ply(cfg.geometry.from_ply)
        else:
            from sadgs.geometry.init import check_init

            check_init(scene, cfg.geometry)
    if not run.is_complete("priors"):
        cfg = dataclasses.replace(cfg, priors=preflight_priors(cfg.priors, scene, cfg.text_encoder))
    evaluation = cfg.evaluation
    if evaluation.labels is not None:
        check_labels(evaluation.protocol, Path(evaluation.labels), scene, evaluation.frames)
    if not run.is_complete("semantic"):
        check_free_disk(run, estimated_run_bytes(scene, cfg))
    return cfg


def ensure_geometry(run: RunFolder, data: Path, cfg: PipelineConfig, runtime: Runtime, progress: bool) -> None:
    from sadgs.geometry.stage import run_geometry

    run_geometry(data, run.root, cfg, runtime, resume=_resumable(run, "geometry"), progress=progress)


def ensure_priors(run: RunFolder, data: Path, cfg: PipelineConfig, runtime: Runtime, progress: bool) -> None:
    from sadgs.priors.stage import run_priors

    run_priors(data, run, cfg, runtime)


def ensure_semantic(run: RunFolder, data: Path, cfg: PipelineConfig, runtime: Runtime, progress: bool) -> None:
    from sadgs.semantic.stage import run_semantic

    run_semantic(run.root, cfg.semantic, runtime, resume=_resumable(run, "semantic"), progress=progress)


def run_queries(run: RunFolder, queries: Sequence[str], cfg: PipelineConfig, runtime: Runtime) -> None:
    """`sadgs query` for each text (relevancy, mask and overlay per test view), recorded as the stage `query`."""
    from sadgs.query.stage import run_query

    with run.stage("query") as record:
        run_query(run.root, queries, (), cfg, runtime, verbose=False)
        for text in queries:
            record.output(run.query_dir(text) / "query.json")
        record.metrics.update(queries=list(queries), **query_settings(cfg))


def query_settings(cfg: PipelineConfig) -> dict[str, Any]:
    """What the query stage's outputs depend on besides the texts: the decoding and query sections (the masks,
    the figures, the 3D extraction)."""
    import json

    from sadgs.config import to_dict

    return json.loads(json.dumps({"decoding": to_dict(cfg.decoding), "query": to_dict(cfg.query)}))  # as the manifest holds it


def queries_complete(run: RunFolder, queries: Sequence[str], cfg: PipelineConfig) -> bool:
    """Complete, for the same texts and query settings (otherwise they are redone)."""
    if not run.is_complete("query"):
        return False
    metrics = run.manifest()["stages"]["query"].get("metrics", {})
    return metrics.get("queries") == list(queries) and {k: metrics.get(k) for k in ("decoding", "query")} == query_settings(cfg)


def eval_complete(run: RunFolder, cfg: PipelineConfig) -> bool:
    """Complete, and made from the same labels, frame selection and temperature (otherwise it is redone)."""
    from sadgs.evaluation.run_eval import eval_stage_name

    labels, frames = cfg.evaluation.labels, cfg.evaluation.frames
    name = eval_stage_name(cfg.evaluation.protocol)
    if not run.is_complete(name):
        return False
    metrics = run.manifest()["stages"][name].get("metrics", {})
    return (metrics.get("labels") == str(Path(labels).resolve()) and metrics.get("frames_selection") == frames
            and metrics.get("temperature") == cfg.decoding.temperature)


def run_pipeline(
    data: Path,
    out: Path,
    cfg: PipelineConfig,
    *,
    queries: Sequence[str] = (),
    progress: bool = True,
    stop_after: Optional[str] = None,
) -> dict[str, float]:
    """Run (or resume) every stage of a run folder; returns {stage: seconds} of the stages this call ran.

    Everything that can fail on the user's input is checked first (`preflight`), so a bad flag fails in
    seconds, not after geometry has trained; when `data` has no poses, the checks that read the capture run
    once the poses stage has made it. `stop_after` ends the pipeline after the named stage (the benchmark
    shares geometry and priors)."""
    from sadgs.errors import SadgsError, input_error
    from sadgs.evaluation.protocols import get_protocol
    from sadgs.evaluation.run_eval import eval_stage_name, evaluate_run
    from sadgs.geometry.poses import STAGE as POSES
    from sadgs.geometry.poses import poses_stage
    from sadgs.pipeline.report import write_run_report
    from sadgs.runtime import start_runtime

    source, run = Path(data), RunFolder(out)
    if not source.exists():
        raise input_error(source, "scene folder not found", "pass a COLMAP, LLFF or transforms.json scene folder, "
                          "a folder of photos or a video")
    labels = cfg.evaluation.labels
    if labels is not None:
        get_protocol(cfg.evaluation.protocol)
        if not Path(labels).is_dir():
            raise input_error(labels, "labels folder not found", "pass the folder of frame_*.json (LERF-OVS) or the 3D-OVS scene")
        cfg = dataclasses.replace(cfg, evaluation=dataclasses.replace(cfg.evaluation, labels=Path(labels).resolve()))
    find_poses, data = run_capture(run, source)
    run.check_scene(data)
    runtime = start_runtime(cfg.runtime)
    cfg = prepare_config(run, cfg, data)
    names = stage_names(find_poses, bool(queries), cfg)
    if stop_after is not None and stop_after not in names:
        raise SadgsError(f"unknown stage {stop_after!r} to stop after (stages: {', '.join(names)})")
    seconds: dict[str, float] = {}

    def step(name: str, work: Callable[[], Any], complete: Callable[[], bool]) -> bool:
        """Run one stage unless complete; True when the pipeline stops after it."""
        prefix = f"[{names.index(name) + 1}/{len(names)}] {name}"
        upstream_ran = any(stage in seconds for stage in STAGE_SECTIONS)
        if complete() and not upstream_ran:  # a redone stage's successors are made again from its outputs
            _say(f"{prefix}: complete, skipped")
        else:
            _say(f"{prefix}: {'resuming' if _resumable(run, name) else 'running'}")
            started = time.perf_counter()
            work()
            seconds[name] = round(time.perf_counter() - started, 2)
            _say(f"{prefix}: done in {seconds[name]:.1f} s")
        return name == stop_after

    if find_poses:  # the capture the other checks read is this stage's output
        run.save_config(cfg)
        if step(POSES, lambda: poses_stage(run, source, cfg.poses, progress=progress), lambda: run.is_complete(POSES)):
            write_run_report(run)
            return seconds
    cfg = preflight(data, run, cfg, queries)
    run.save_config(cfg)
    if not run.manifest().get("data"):
        run.set_data(data)
    _say(runtime.describe())
    stage_fns = (("geometry", ensure_geometry), ("priors", ensure_priors), ("semantic", ensure_semantic))
    steps: list[tuple[str, Callable[[], Any], Callable[[], bool]]] = [
        (name, (lambda fn=fn: fn(run, data, cfg, runtime, progress)), (lambda name=name: run.is_complete(name)))
        for name, fn in stage_fns
    ]
    if queries:
        steps.append(("query", lambda: run_queries(run, queries, cfg, runtime), lambda: queries_complete(run, queries, cfg)))
    if labels is not None:
        evaluation = cfg.evaluation
        steps.append((eval_stage_name(evaluation.protocol),
                      lambda: evaluate_run(run.root, evaluation.protocol, Path(evaluation.labels), evaluation.frames, cfg,
                                           runtime, progress=progress),
                      lambda: eval_complete(run, cfg)))
    for name, work, complete in steps:
        if step(name, work, complete):
            break
    write_run_report(run)
    return seconds


@dataclass
class RunCommand:
    """Run every stage on a capture: (poses) → geometry → priors → semantic → (queries) → (eval with --labels).
    Stages whose outputs are complete are skipped, so rerunning an interrupted command resumes it. Bad input
    fails before the first stage starts (before the second, for photos or a video without poses)."""

    scene: Annotated[Path, tyro.conf.Positional, tyro.conf.arg(metavar="DATA")]
    """Capture folder (COLMAP, LLFF or transforms.json); or a folder of photos or a video without poses, whose
    poses `sadgs poses` finds first into RUN/poses (see `--poses.*`)."""
    out: Path
    """Run folder (created, or resumed when it exists: then its recorded config is the starting point)."""
    evaluation: Annotated[EvaluationConfig, tyro.conf.OmitArgPrefixes] = field(default_factory=EvaluationConfig)
    """--labels, --protocol and --frames: what the run is scored on (no evaluation without --labels)."""
    queries: Annotated[tuple[str, ...], tyro.conf.arg(metavar="TEXT")] = ()
    """Texts to query after training (relevancy maps, masks and overlays of the test views)."""
    preset: PresetName = "paper"
    """Starting values of a new run: `paper` (the paper's models, CLIP text space, and iterations), `offline` (the
    paper's iterations with what pip installs: MiniLM, the capture's own tracks) or `demo` (small and fast)."""
    runtime: RuntimeConfig = field(default_factory=RuntimeConfig)
    poses: PosesConfig = field(default_factory=PosesConfig)
    data: DataConfig = field(default_factory=DataConfig)
    geometry: GeometryConfig = field(default_factory=GeometryConfig)
    priors: PriorsConfig = field(default_factory=PriorsConfig)
    text_encoder: TextEncoderConfig = field(default_factory=TextEncoderConfig)
    anchors: AnchorConfig = field(default_factory=AnchorConfig)
    semantic: SemanticConfig = field(default_factory=SemanticConfig)
    decoding: DecodingConfig = field(default_factory=DecodingConfig)
    query: QueryConfig = field(default_factory=QueryConfig)

    def run(self) -> int:
        from sadgs.config import preset

        cfg = with_sections(preset(self.preset), self)
        run_pipeline(self.scene, self.out, cfg, queries=self.queries)
        print(f"report: {self.out / 'report.md'}")
        return 0


@dataclass
class ConfigCommand:
    """Print the resolved config as JSON: a preset's (with any flags given), or the one a run folder records,
    which every later command on that run starts from."""

    run_dir: Annotated[Optional[Path], tyro.conf.Positional, tyro.conf.arg(metavar="RUN")] = None
    """A run folder: print its recorded config.json (with any flags given applied). Without it, the preset's."""
    preset: PresetName = "paper"
    """The preset to print when no run folder is given (`paper`, `offline` or `demo`)."""
    runtime: RuntimeConfig = field(default_factory=RuntimeConfig)
    poses: PosesConfig = field(default_factory=PosesConfig)
    data: DataConfig = field(default_factory=DataConfig)
    geometry: GeometryConfig = field(default_factory=GeometryConfig)
    priors: PriorsConfig = field(default_factory=PriorsConfig)
    text_encoder: TextEncoderConfig = field(default_factory=TextEncoderConfig)
    anchors: AnchorConfig = field(default_factory=AnchorConfig)
    semantic: SemanticConfig = field(default_factory=SemanticConfig)
    decoding: DecodingConfig = field(default_factory=DecodingConfig)
    query: QueryConfig = field(default_factory=QueryConfig)
    evaluation: EvaluationConfig = field(default_factory=EvaluationConfig)

    def run(self) -> int:
        import json

        from sadgs.config import preset, to_dict

        if self.run_dir is not None and not RunFolder(self.run_dir).has_config():
            raise input_error(self.run_dir, "no config.json: not a run folder", "give a folder made by `sadgs run` or drop it")
        print(json.dumps(to_dict(with_sections(preset(self.preset), self)), indent=2, ensure_ascii=False))
        return 0
