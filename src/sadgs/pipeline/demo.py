"""`sadgs demo`: the embedded main job, end to end on the synthetic tabletop scene.

DIR/scene is generated (`sadgs synth`), then DIR is a run folder: geometry (demo preset) → priors from the
scene's simulated tracker masks and descriptions (`import-gg:` and `file:`, as a real capture's DEVA / VLM
outputs would be) → SAD + GSFL → queries → LERF-OVS evaluation on the held-out views → DIR/report.md and
DIR/report.json. Rerunning resumes: complete stages are skipped.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Optional, Sequence

import tyro

from sadgs.config import (
    DataConfig,
    DecodingConfig,
    GeometryConfig,
    PipelineConfig,
    PresetName,
    QueryConfig,
    RuntimeConfig,
    SemanticConfig,
    preset,
    with_sections,
)
from sadgs.run_folder import RunFolder

DEMO_QUERIES = ("red mug", "egg", "green apple")
"""Queries shown in the report: two of the scene's look-alike pairs (mugs, apples) and a nested object."""
SCENE_STAGE = "scene"


def scene_paths(run: RunFolder, scene: str) -> tuple[Path, Path]:
    """Where a run's generated scene lives: (RUN/scene, its LERF-OVS labels of the spec's scene name)."""
    scene_dir = run.root / "scene"
    return scene_dir, scene_dir / "label" / scene


def ensure_scene(run: RunFolder, spec_path: Optional[Path], seed: int, progress: bool = True) -> tuple[Path, Path]:
    """Generate DIR/scene once (recorded as the stage `scene`); returns (scene folder, its LERF-OVS labels)."""
    from sadgs.errors import SadgsError
    from sadgs.synthetic import generate_scene, load_spec

    spec = load_spec(spec_path)
    scene_dir, labels = scene_paths(run, spec.scene)
    wanted = {"seed": seed, "spec": str(Path(spec_path).resolve()) if spec_path else "default"}
    if run.is_complete(SCENE_STAGE):
        made = run.manifest()["stages"][SCENE_STAGE].get("metrics", {})
        if {k: made.get(k) for k in wanted} != wanted:
            raise SadgsError(f"{run.root}: holds the demo of {made.get('spec')} seed {made.get('seed')}, not "
                             f"{wanted['spec']} seed {seed} (pass another --out)")
    else:
        with run.stage(SCENE_STAGE) as record:
            summary = generate_scene(spec, seed, scene_dir, spec_path=spec_path, overwrite=True, progress=progress)
            record.output(scene_dir / "synth.json")
            record.metrics.update(wanted, views=summary.get("views"), tracks=summary.get("tracks"))
    return scene_dir, labels


def demo_config(scene_dir: Path, labels: Path, base: PipelineConfig) -> PipelineConfig:
    """Priors come from the scene's simulated tracker masks and noisy descriptions; the held-out views are
    scored on its LERF-OVS labels."""
    priors = dataclasses.replace(base.priors, masks=f"import-gg:{scene_dir / 'object_mask'}",
                                 describer=f"file:{scene_dir / 'descriptions.json'}")
    evaluation = dataclasses.replace(base.evaluation, labels=labels, protocol="lerf-ovs", frames="test")
    return dataclasses.replace(base, priors=priors, evaluation=evaluation)


def run_demo(
    out: Path,
    cfg: PipelineConfig,
    *,
    spec: Optional[Path] = None,
    seed: int = 0,
    queries: Sequence[str] = DEMO_QUERIES,
    progress: bool = True,
) -> dict[str, Any]:
    """The whole demo into `out`; returns report.json's content."""
    from sadgs.io import read_json
    from sadgs.pipeline.run import run_pipeline

    run = RunFolder(out)
    scene_dir, labels = ensure_scene(run, spec, seed, progress)
    run_pipeline(scene_dir, out, demo_config(scene_dir, labels, cfg), queries=queries, progress=progress)
    return read_json(run.root / "report.json")


@dataclass
class DemoCommand:
    """Generate the synthetic tabletop scene and run the whole pipeline on it: geometry, priors from its simulated
    tracker masks and descriptions, SAD + GSFL, queries, LERF-OVS evaluation on the held-out views; writes
    DIR/report.md (numbers, stage times, query overlays, anchor similarity, GSFL curves) and DIR/report.json."""

    out: Path
    """Folder of the demo: DIR/scene (generated) and the run (DIR/geometry, ..., DIR/report.md)."""
    spec: Optional[Path] = None
    """Synthetic scene spec (YAML, see `sadgs synth`); default: the shipped tabletop spec."""
    seed: int = 0
    """Seed of the scene's noise (sparse points, tracker errors, description outliers)."""
    queries: Annotated[tuple[str, ...], tyro.conf.arg(metavar="TEXT")] = DEMO_QUERIES
    """Texts to query after training; their overlays go into the report."""
    preset: PresetName = "demo"
    """Starting values: `demo` (small and fast, deterministic), `offline` or `paper` (see `sadgs run --help`)."""
    runtime: RuntimeConfig = field(default_factory=RuntimeConfig)
    data: DataConfig = field(default_factory=DataConfig)
    geometry: GeometryConfig = field(default_factory=GeometryConfig)
    semantic: SemanticConfig = field(default_factory=SemanticConfig)
    decoding: DecodingConfig = field(default_factory=DecodingConfig)
    query: QueryConfig = field(default_factory=QueryConfig)

    def run(self) -> int:
        cfg = with_sections(preset(self.preset), self)
        numbers = run_demo(self.out, cfg, spec=self.spec, seed=self.seed, queries=self.queries)
        stages = numbers["stages"]
        sem, geo = numbers["semantic"], numbers["geometry"]
        print("stage times: " + ", ".join(f"{k} {v:.1f} s" for k, v in stages.items() if v is not None)
              + f" (total {sum(v for v in stages.values() if v):.1f} s)")
        psnr = f"{geo['psnr']:.2f} dB" if geo.get("psnr") is not None else "n/a"
        miou = f"{100 * sem['miou']:.1f}%" if sem.get("miou") is not None else "n/a"
        loc = f"{100 * sem['loc_acc']:.1f}%" if sem.get("loc_acc") is not None else "n/a"
        print(f"geometry PSNR {psnr}; held-out LERF-OVS mIoU {miou}, localization {loc}")
        print(f"report: {self.out / 'report.md'}")
        return 0
