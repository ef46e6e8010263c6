"""`sadgs bench synthetic`: the paper's ablations on generated demo scenes, as mean ± std over seeds.

Per seed, DIR/seed_<k> is a demo run folder (scene, geometry, priors), made once; each variant is a run folder
DIR/seed_<k>/variants/<name> whose geometry/ and priors/ link to the shared ones, so only the semantic field
is trained per variant. Every variant is scored with LERF-OVS on the held-out views; the tracker-label error
before and after GSFL comes from the semantic stage's ground-truth accounting (GSFL variants only).
Rerunning resumes: complete variants are not retrained.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Literal, Optional, Sequence

import numpy as np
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
from sadgs.runs import RunFolder


def _gsfl(scfg: SemanticConfig, **changes: Any) -> SemanticConfig:
    return dataclasses.replace(scfg, gsfl=dataclasses.replace(scfg.gsfl, **changes))


VARIANTS: dict[str, Callable[[SemanticConfig], SemanticConfig]] = {
    "per-view targets": lambda s: _gsfl(dataclasses.replace(s, targets="per-view"), enabled=False),
    "SAD only": lambda s: _gsfl(dataclasses.replace(s, targets="anchor"), enabled=False),
    "SAD+GSFL": lambda s: _gsfl(dataclasses.replace(s, targets="anchor"), enabled=True),
    "SAD+GSFL w/o gate 1": lambda s: _gsfl(dataclasses.replace(s, targets="anchor"), enabled=True, gate1=False),
    "SAD+GSFL w/o gate 2": lambda s: _gsfl(dataclasses.replace(s, targets="anchor"), enabled=True, gate2=False),
    "SAD+GSFL w/o gate 3": lambda s: _gsfl(dataclasses.replace(s, targets="anchor"), enabled=True, gate3=False),
}
"""Benchmark variant → how it changes the semantic config (geometry and priors are shared)."""

METRICS = (("miou", "mIoU (%)"), ("loc_acc", "loc. acc. (%)"),
           ("label_error_before", "tracker-label error before GSFL (%)"), ("label_error_after", "after GSFL (%)"))


def variant_slug(name: str) -> str:
    return "".join(c if c.isalnum() else "_" for c in name.lower()).strip("_").replace("__", "_")


def variant_folder(base: RunFolder, name: str) -> RunFolder:
    """A run folder for one variant that shares the base run's geometry and priors (relative symlinks)."""
    from sadgs.io import write_json

    root = base.root / "variants" / variant_slug(name)
    root.mkdir(parents=True, exist_ok=True)
    for stage in ("geometry", "priors"):
        link = root / stage
        if not link.exists():
            os.symlink(os.path.relpath(base.root / stage, root), link, target_is_directory=True)
    run = RunFolder(root)
    if not run.manifest_path.exists():
        manifest = base.manifest()
        write_json(run.manifest_path, {"data": manifest["data"],
                                       "stages": {s: manifest["stages"][s] for s in ("geometry", "priors")}})
        run.save_config(base.load_config())
    return run


def _mean_std(values: Sequence[Optional[float]]) -> tuple[Optional[float], Optional[float], int]:
    """Mean and sample standard deviation (ddof = 1; 0 for one seed) over the seeds that have the value."""
    present = [float(v) for v in values if v is not None]
    if not present:
        return None, None, 0
    return float(np.mean(present)), float(np.std(present, ddof=1)) if len(present) > 1 else 0.0, len(present)


def variant_numbers(run: RunFolder) -> dict[str, Optional[float]]:
    from sadgs.pipeline.report import report_numbers

    sem = report_numbers(run)["semantic"]
    return {"miou": sem["miou"], "loc_acc": sem["loc_acc"], "label_error_before": sem["tracker_label_error_before"],
            "label_error_after": sem["tracker_label_error_after"]}


def bench_table(per_seed: dict[str, dict[str, dict[str, Optional[float]]]], variants: Sequence[str]) -> tuple[str, dict]:
    """Markdown table and JSON summary of mean ± std over seeds per variant and metric."""
    summary: dict[str, dict[str, Any]] = {}
    rows = []
    for name in variants:
        summary[name] = {}
        cells = [name]
        for key, _ in METRICS:
            mean, std, n = _mean_std([per_seed[seed][name][key] for seed in per_seed if name in per_seed[seed]])
            summary[name][key] = {"mean": mean, "std": std, "seeds": n}
            cells.append("–" if mean is None else f"{100 * mean:.1f} ± {100 * std:.1f}")
        rows.append(cells)
    header = ["variant"] + [label for _, label in METRICS]
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines) + "\n", summary


def run_bench(
    out: Path,
    cfg: PipelineConfig,
    *,
    spec: Optional[Path] = None,
    seeds: int = 3,
    variants: Sequence[str] = tuple(VARIANTS),
    progress: bool = True,
) -> dict[str, Any]:
    """Every (seed, variant) run into `out`; writes out/bench.json and out/bench.md and returns the JSON."""
    from sadgs.errors import SadgsError
    from sadgs.io import write_json, write_text
    from sadgs.pipeline.demo import demo_config, ensure_scene
    from sadgs.pipeline.run import run_pipeline

    unknown = [v for v in variants if v not in VARIANTS]
    if unknown:
        raise SadgsError(f"unknown variant {unknown[0]!r} (variants: {', '.join(VARIANTS)})")
    if seeds < 1:
        raise SadgsError(f"--seeds must be at least 1, got {seeds}")
    per_seed: dict[str, dict[str, dict[str, Optional[float]]]] = {}
    seconds: dict[str, dict[str, float]] = {}
    for seed in range(seeds):
        base = RunFolder(Path(out) / f"seed_{seed}")
        scene_dir, labels = ensure_scene(base, spec, seed, progress)
        seed_cfg = demo_config(scene_dir, labels, cfg)
        print(f"sadgs bench: seed {seed}: geometry and priors", flush=True)
        seconds[str(seed)] = run_pipeline(scene_dir, base.root, seed_cfg, progress=progress,
                                          stop_after="priors")
        per_seed[str(seed)] = {}
        for name in variants:
            run = variant_folder(base, name)
            print(f"sadgs bench: seed {seed}: {name}", flush=True)
            variant_cfg = dataclasses.replace(seed_cfg, semantic=VARIANTS[name](seed_cfg.semantic))
            ran = run_pipeline(scene_dir, run.root, variant_cfg, progress=progress)
            seconds[str(seed)].update({f"{name}: {k}": v for k, v in ran.items()})
            per_seed[str(seed)][name] = variant_numbers(run)
    table, summary = bench_table(per_seed, variants)
    result = {"protocol": "lerf-ovs", "frames": "test", "seeds": seeds, "spec": str(spec) if spec else "default",
              "semantic_iterations": cfg.semantic.iterations, "geometry_iterations": cfg.geometry.iterations,
              "std": "sample standard deviation over seeds (ddof = 1)", "summary": summary, "per_seed": per_seed,
              "seconds": seconds}
    write_json(Path(out) / "bench.json", result)
    write_text(Path(out) / "bench.md",
               f"# sadgs bench synthetic ({seeds} seed{'s' if seeds > 1 else ''}, LERF-OVS on the held-out views, mean ± std)\n\n{table}")
    return result


@dataclass
class BenchCommand:
    """Synthetic benchmark on generated demo scenes (seeds 0..N−1): per-view targets, SAD only, SAD+GSFL and
    SAD+GSFL without each gate; held-out LERF-OVS mIoU and localization, tracker-label error before/after GSFL."""

    suite: tyro.conf.Positional[Literal["synthetic"]]
    """Benchmark suite (only `synthetic`: the generated tabletop scenes)."""
    out: Path
    """Folder for the per-seed runs, bench.md and bench.json."""
    spec: Optional[Path] = None
    """Synthetic scene spec (YAML); default: the shipped tabletop spec."""
    seeds: int = 3
    variants: tuple[str, ...] = tuple(VARIANTS)
    """Variants to run (default: all)."""
    preset: PresetName = "demo"
    """Starting values of every run: `demo` (small and fast, deterministic) or `paper`."""
    runtime: RuntimeConfig = field(default_factory=RuntimeConfig)
    data: DataConfig = field(default_factory=DataConfig)
    geometry: GeometryConfig = field(default_factory=GeometryConfig)
    semantic: SemanticConfig = field(default_factory=SemanticConfig)
    decoding: DecodingConfig = field(default_factory=DecodingConfig)

    def run(self) -> int:
        cfg = with_sections(preset(self.preset), self)
        run_bench(self.out, cfg, spec=self.spec, seeds=self.seeds, variants=self.variants)
        print((self.out / "bench.md").read_text())
        print(f"wrote {self.out / 'bench.json'}")
        return 0
