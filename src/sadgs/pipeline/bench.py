"""`sadgs bench synthetic`: the paper's ablations on generated demo scenes, per tracker failure mode, as mean ±
std over seeds.

A cell (seed, failure mode, variant) is a run folder whose semantic stage is trained and scored. Layout, so
that each expensive thing is made once:

    DIR/seed_<k>/                      the seed's demo run: its scene (the spec's own noise) and geometry, which
                                       does not depend on the tracker noise (the images and sparse points are
                                       the same for every mode)
    DIR/seed_<k>/variants/<variant>/   a cell of the spec's own noise (no --failures): priors of seed_<k>
    DIR/seed_<k>/failures/<mode>/      the scene with only that failure mode on (same seed) and its priors,
                                       geometry linked to the seed's
    DIR/seed_<k>/failures/<mode>/variants/<variant>/   a cell: geometry and priors linked, semantic + eval

Every cell is scored with LERF-OVS on the held-out views; GSFL's fixed / broken pixels come from the semantic
stage's ground-truth pass (GSFL variants only). Rerunning resumes: complete cells are not retrained.

Each run folder is a task of `sadgs batch`'s runner (`pipeline.runner.run_tasks`), in three phases: the seeds'
scenes and geometry, the failure scenes and their priors, the cells; `--ray` spreads each phase over Ray tasks.
What a task printed goes to `<its folder>.log` beside it (e.g. DIR/seed_0.log, .../variants/sad_only.log).
The variants are `bench_variants`; a cell's numbers, the tables and the figure `bench_results`.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal, Optional, Sequence

import tyro

from sadgs.config import (
    DataConfig,
    DecodingConfig,
    GeometryConfig,
    PipelineConfig,
    PresetName,
    RuntimeConfig,
    SemanticConfig,
    preset,
    with_sections,
)
from sadgs.pipeline.bench_results import SPEC_NOISE, bench_markdown, bench_table, cell_numbers, plot_bench
from sadgs.pipeline.bench_variants import DEFAULT_VARIANTS, VARIANTS
from sadgs.provenance import command_line, machine, source_commit
from sadgs.run_folder import RunFolder
from sadgs.synthetic.tracker_spec import FAILURE_MODES


FAILURE_CHOICES = FAILURE_MODES + ("all",)


def variant_slug(name: str) -> str:
    slug = "".join(c if c.isalnum() else "_" for c in name.lower().replace("∇", "grad")).strip("_")
    while "__" in slug:
        slug = slug.replace("__", "_")
    return slug


def linked_run(root: Path, source: RunFolder, stages: Sequence[str], data: Path) -> RunFolder:
    """A run folder at `root` whose `stages` are relative symlinks to `source`'s, made from the scene `data`."""
    from sadgs.io import write_json

    root.mkdir(parents=True, exist_ok=True)
    for stage in stages:
        link = root / stage
        if not link.exists():
            os.symlink(os.path.relpath(source.root / stage, root), link, target_is_directory=True)
    run = RunFolder(root)
    if not run.manifest_path.exists():
        manifest = source.manifest()
        write_json(run.manifest_path, {"data": str(Path(data).resolve()), "stages": {s: manifest["stages"][s] for s in stages}})
        run.save_config(source.load_config())
    return run


def variant_folder(base: RunFolder, name: str) -> RunFolder:
    """A cell's run folder: shares the base run's geometry and priors."""
    return linked_run(base.root / "variants" / variant_slug(name), base, ("geometry", "priors"), base.data_path())


def failure_root(base: RunFolder, mode: str) -> Path:
    """DIR/seed_k/failures/<mode>: the run folder of one failure mode's scene."""
    return base.root / "failures" / mode


def failure_run(base: RunFolder, mode: str, spec_path: Optional[Path], seed: int, progress: bool) -> tuple[Path, Path, RunFolder]:
    """DIR/seed_k/failures/<mode>: the scene with only `mode` on (`all`: every mode) made once, geometry linked to
    the seed's; returns (scene folder, its LERF-OVS labels, the run)."""
    from sadgs.errors import SadgsError
    from sadgs.synthetic import generate_scene, load_spec
    from sadgs.synthetic.spec import only_failures

    from sadgs.pipeline.demo import scene_paths

    spec = only_failures(load_spec(spec_path), FAILURE_MODES if mode == "all" else (mode,))
    root = failure_root(base, mode)
    scene_dir, labels = scene_paths(RunFolder(root), spec.scene)
    run = linked_run(root, base, ("geometry",), scene_dir)
    wanted = {"seed": seed, "spec": str(Path(spec_path).resolve()) if spec_path else "default", "failures": mode}
    if run.is_complete("scene"):
        made = run.manifest()["stages"]["scene"].get("metrics", {})
        if {k: made.get(k) for k in wanted} != wanted:
            raise SadgsError(f"{root}: holds the scene of {made}, not {wanted} (pass another --out)")
    else:
        with run.stage("scene") as record:
            summary = generate_scene(spec, seed, scene_dir, spec_path=spec_path, overwrite=True, progress=progress)
            record.output(scene_dir / "synth.json")
            record.metrics.update(wanted, wrong_foreground_fraction=summary["wrong_foreground_fraction"])
    return scene_dir, labels, run


def _log(root: Path) -> Path:
    return root.parent / f"{root.name}.log"


def _depends(records: dict[str, dict[str, Any]], name: str, on: str) -> bool:
    """Whether task `name` can run: `on` is complete; else it is recorded as failed, naming why."""
    from sadgs.pipeline.batch_summary import scene_record

    if records.get(on, {}).get("status") == "complete":
        return True
    records[name] = scene_record("failed", error=f"not run: {on} is {records.get(on, {}).get('status', 'missing')}")
    print(f"sadgs bench: {name}: {records[name]['error']}", file=sys.stderr, flush=True)
    return False


def run_bench(
    out: Path,
    cfg: PipelineConfig,
    *,
    spec: Optional[Path] = None,
    seeds: int = 3,
    variants: Sequence[str] = DEFAULT_VARIANTS,
    failures: Sequence[str] = (),
    progress: bool = True,
    ray: Optional[str] = None,
    max_parallel: int = 0,
    retries: int = 1,
    cpus_per_task: int = 1,
) -> dict[str, Any]:
    """Every cell (seed × failure mode × variant) into `out`; writes out/bench.json, out/bench.md and out/bench.png
    and returns the JSON. No `failures`: one mode, the spec's own noise.

    The work runs on `sadgs batch`'s machinery in three phases, each a list of independent tasks: each seed's
    scene and geometry, then each (seed, mode)'s scene and priors, then the cells. `ray` runs every phase's tasks
    as Ray tasks (`sadgs batch --ray`); a task that fails is retried, then reported, and the tasks that need it
    are skipped; the others go on."""

    from sadgs.errors import SadgsError
    from sadgs.io import write_json, write_text
    from sadgs.pipeline.runner import Executors, check_parallel_options, run_tasks
    from sadgs.pipeline.tasks import Task
    from sadgs.pipeline.demo import demo_config, ensure_scene, scene_paths
    from sadgs.synthetic import load_spec

    started, machine_start = time.perf_counter(), machine()
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown:
        raise SadgsError(f"unknown variant {unknown[0]!r} (variants: {', '.join(VARIANTS)})")
    bad = [f for f in failures if f not in FAILURE_CHOICES]
    if bad:
        raise SadgsError(f"unknown failure mode {bad[0]!r} for --failures (choose from: {', '.join(FAILURE_CHOICES)})")
    if seeds < 1:
        raise SadgsError(f"--seeds must be at least 1, got {seeds}")
    check_parallel_options(ray, max_parallel, retries, cpus_per_task, unit="tasks", cpus_flag="--cpus-per-task")
    scene_name = load_spec(spec).scene
    modes = list(dict.fromkeys(failures)) or [SPEC_NOISE]
    out = Path(out).resolve()  # Ray workers may run in another working directory
    records: dict[str, dict[str, Any]] = {}
    executors = Executors(ray, cpus_per_task, "--cpus-per-task")

    def run_phase(tasks: list[Task], what: str) -> None:
        run_tasks(executors, tasks, records, max_parallel=max_parallel, retries=retries, progress=progress,
                  desc=f"sadgs bench: {what}", unit="task")

    try:
        seed_tasks, bases = [], {}
        for seed in range(seeds):
            base = RunFolder(out / f"seed_{seed}")
            scene_dir, labels = scene_paths(base, scene_name)
            make = functools.partial(ensure_scene, base, spec, seed, False)
            if base.is_complete("scene"):
                make()  # only checks that the folder holds this seed's scene
            bases[seed] = base
            seed_tasks.append(Task(name=f"seed {seed}", where=f"seed {seed}", root=base.root, log=_log(base.root),
                                   data=scene_dir, cfg=demo_config(scene_dir, labels, cfg),
                                   stop_after="priors" if SPEC_NOISE in modes else "geometry", prepare=make))
        run_phase(seed_tasks, "geometry" + (" and priors" if SPEC_NOISE in modes else ""))

        mode_tasks, mode_runs = [], {}
        for seed, base in bases.items():
            for mode in modes:
                name = f"seed {seed}: {mode}"
                if mode == SPEC_NOISE:
                    scene_dir, labels = scene_paths(base, scene_name)
                    mode_runs[seed, mode] = (base, demo_config(scene_dir, labels, cfg), scene_dir, f"seed {seed}")
                    continue
                if not _depends(records, name, f"seed {seed}"):
                    for variant in variants:
                        _depends(records, f"{name}: {variant}", name)
                    continue
                root = failure_root(base, mode)
                scene_dir, labels = scene_paths(RunFolder(root), scene_name)
                make = functools.partial(failure_run, base, mode, spec, seed, False)
                if RunFolder(root).is_complete("scene"):
                    make()
                mode_cfg = demo_config(scene_dir, labels, cfg)
                mode_runs[seed, mode] = (RunFolder(root), mode_cfg, scene_dir, name)
                mode_tasks.append(Task(name=name, where=name, root=root, log=_log(root), data=scene_dir, cfg=mode_cfg,
                                       stop_after="priors", prepare=make))
        run_phase(mode_tasks, "failure scenes and priors")

        cell_tasks = []  # variant by variant, so that a bench cut short has every seed of the first variants
        for variant in variants:
            for (seed, mode), (mode_run, mode_cfg, scene_dir, mode_name) in sorted(
                    mode_runs.items(), key=lambda item: (modes.index(item[0][1]), item[0][0])):
                name = f"seed {seed}: {mode}: {variant}"
                if not _depends(records, name, mode_name):
                    continue
                run = variant_folder(mode_run, variant)
                variant_cfg = dataclasses.replace(mode_cfg, semantic=VARIANTS[variant](mode_cfg.semantic))
                cell_tasks.append(Task(name=name, where=name, root=run.root, log=_log(run.root), data=scene_dir,
                                       cfg=variant_cfg))
        run_phase(cell_tasks, "cells")
    finally:
        executors.close()

    per_seed: dict[str, dict[str, dict[str, dict[str, Optional[float]]]]] = {m: {} for m in modes}
    for (seed, mode), (mode_run, *_rest) in mode_runs.items():
        cells = {variant: cell_numbers(variant_folder(mode_run, variant)) for variant in variants
                 if records.get(f"seed {seed}: {mode}: {variant}", {}).get("status") == "complete"}
        if cells:
            per_seed[mode][str(seed)] = cells
    summary = {mode: bench_table(per_seed[mode], variants)[1] for mode in modes}
    depth_terms = {name: VARIANTS[name](cfg.semantic).gsfl.depth_term for name in variants}
    failed = {name: r["error"] for name, r in records.items() if r["status"] != "complete"}
    result = {"protocol": "lerf-ovs", "frames": "test", "seeds": seeds, "spec": str(spec) if spec else "default",
              "failures": modes, "variants": list(variants), "depth_term": depth_terms,
              "semantic_iterations": cfg.semantic.iterations, "geometry_iterations": cfg.geometry.iterations,
              "std": "sample standard deviation over seeds (ddof = 1)",
              "shares": "gsfl_fixed_share = fixed / tracker-wrong pixels, gsfl_broken_share = broken / tracker-right "
                        "pixels (tracker foreground with an anchor, GSFL's final pass over the training views)",
              "summary": summary, "per_seed": per_seed, "failed": failed,
              "tasks": {name: {k: r[k] for k in ("status", "error", "attempts", "skipped", "stages", "run")}
                        for name, r in records.items()}}
    result["provenance"] = {"commit": source_commit(), "command": command_line(), "machine_start": machine_start,
                            "machine_end": machine(), "seconds": round(time.perf_counter() - started, 1)}
    write_json(out / "bench.json", result)
    plot_bench(out / "bench.png", summary, variants)
    write_text(out / "bench.md", bench_markdown(result))
    return result


@dataclass
class BenchCommand:
    """Synthetic benchmark on generated demo scenes (seeds 0..N−1), per tracker failure mode: per-view targets, SAD
    only, SAD+GSFL (either geometric term), without each gate or the anchor EMA; held-out LERF-OVS mIoU and
    localization, GSFL's fixed and broken pixels against ground truth and where the wrong ones were stopped."""

    suite: tyro.conf.Positional[Literal["synthetic"]]
    """Benchmark suite (only `synthetic`: the generated tabletop scenes)."""
    out: Path
    """Folder for the per-seed runs, bench.md, bench.png and bench.json."""
    spec: Optional[Path] = None
    """Synthetic scene spec (YAML); default: the shipped tabletop spec."""
    seeds: int = 3
    failures: tuple[str, ...] = ()
    """Failure modes, one scene each with only that mode on at the spec's rates (`all`: every mode together):
    bleeding, inconsistency, merge, split, swap, leakage, missed, spurious, reentry, all. None: the spec's own noise."""
    variants: tuple[str, ...] = DEFAULT_VARIANTS
    """Variants to run: per-view targets, SAD only, SAD+GSFL, SAD+GSFL absolute ∇D, SAD+GSFL relative ∇D/D,
    SAD+GSFL w/o gate 1 (2, 3), SAD+GSFL w/o anchor EMA, SAD+GSFL adaptive (distilled), and lift, lift+GSFL,
    lift+GSFL w/o gate 1, lift+GSFL adaptive (the lifted field); each adaptive one also `w/o relative gate 1`,
    `w/o pair margin`, `w/o background`."""
    preset: PresetName = "demo"
    """Starting values of every run: `demo` (small and fast, deterministic), `offline` or `paper` (see `sadgs run --help`)."""
    runtime: RuntimeConfig = field(default_factory=RuntimeConfig)
    data: DataConfig = field(default_factory=DataConfig)
    geometry: GeometryConfig = field(default_factory=GeometryConfig)
    semantic: SemanticConfig = field(default_factory=SemanticConfig)
    decoding: DecodingConfig = field(default_factory=DecodingConfig)
    ray: Annotated[Optional[str], tyro.conf.arg(metavar="local|auto|ADDRESS")] = None
    """Run each task (a seed's geometry, a failure scene's priors, a cell) as a Ray task, as `sadgs batch --ray`
    does: `local`, `auto` or a cluster ADDRESS. Without it, tasks run one after another in this process."""
    max_parallel: int = 0
    """With --ray: at most this many tasks at once (0 = as many as the cluster's resources allow)."""
    retries: int = 1
    """Attempts after the first for a task that crashes or whose worker dies (a user error is not retried)."""
    cpus_per_task: int = 1
    """With --ray: CPU cores each task reserves, and the torch threads it runs with."""

    def run(self) -> int:
        cfg = with_sections(preset(self.preset), self)
        result = run_bench(self.out, cfg, spec=self.spec, seeds=self.seeds, variants=self.variants,
                           failures=self.failures, ray=self.ray, max_parallel=self.max_parallel, retries=self.retries,
                           cpus_per_task=self.cpus_per_task)
        print((self.out / "bench.md").read_text())
        print(f"wrote {self.out / 'bench.json'}")
        if result["failed"]:
            print(f"sadgs bench: {len(result['failed'])} tasks did not complete (see {self.out / 'bench.md'}); "
                  "rerun the same command to retry them", file=sys.stderr)
        return 1 if result["failed"] else 0
