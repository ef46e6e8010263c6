"""`sadgs demo` and `sadgs bench synthetic` end to end at toy settings (40×30 scene, 10 views, 10 iterations).

The demo is made in BENCH/seed_0, where the benchmark then finds seed 0's geometry and priors complete and only
trains the semantic variants: one real pipeline run serves both tests."""

from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path

import numpy as np
import pytest
import yaml

from sadgs.config import demo_preset
from sadgs.errors import SadgsError
from sadgs.pipeline.bench import run_bench, variant_folder
from sadgs.pipeline.bench_results import bench_table
from sadgs.pipeline.demo import run_demo
from sadgs.run_folder import RunFolder

pytestmark = pytest.mark.slow  # end-to-end runs: left out of the fast tier (-m "not slow")

ITERATIONS = 10


def toy_config():
    cfg = demo_preset()
    return dataclasses.replace(
        cfg,
        geometry=dataclasses.replace(cfg.geometry, iterations=ITERATIONS),
        semantic=dataclasses.replace(cfg.semantic, iterations=ITERATIONS),
    )


@pytest.fixture(scope="module")
def toy_spec(tmp_path_factory) -> Path:
    from sadgs.synthetic import DEFAULT_SPEC

    spec = yaml.safe_load(Path(DEFAULT_SPEC).read_text())
    spec["image"].update(width=40, height=30, supersample=1)
    spec["orbit"]["views"] = 10
    spec["sparse"]["points"] = 400
    spec.setdefault("tracker", {}).setdefault("reentry", {})["enabled"] = False  # 10 views: nothing leaves and returns
    path = tmp_path_factory.mktemp("spec") / "toy.yaml"
    path.write_text(yaml.safe_dump(spec))
    return path


@pytest.fixture(scope="module")
def demo_dir(tmp_path_factory, toy_spec) -> Path:
    out = tmp_path_factory.mktemp("bench") / "seed_0"
    run_demo(out, toy_config(), spec=toy_spec, seed=0, progress=False)
    return out


def test_demo_writes_report_with_numbers_times_and_figures(demo_dir):
    numbers = json.loads((demo_dir / "report.json").read_text())
    assert set(numbers["stages"]) == {"scene", "geometry", "priors", "semantic", "query", "eval-lerf-ovs"}
    assert all(seconds > 0 for seconds in numbers["stages"].values())
    assert np.isfinite(numbers["geometry"]["psnr"])
    assert 0.0 <= numbers["semantic"]["miou"] <= 1.0
    assert 0.0 <= numbers["semantic"]["loc_acc"] <= 1.0
    evaluated = json.loads((demo_dir / "eval" / "lerf-ovs.json").read_text())
    assert evaluated["frames_selection"] == "test"
    held_out = {c.name for c in __import__("sadgs.scene", fromlist=["load_scene"]).load_scene(
        demo_dir / "scene", demo_preset().data).test_cameras}
    assert len(evaluated["frames"]) == len(held_out) > 0
    report = (demo_dir / "report.md").read_text()
    assert report.startswith("# sadgs demo: seed_0")
    recorded = RunFolder(demo_dir).load_config()
    assert recorded.preset == "demo" and recorded.runtime.deterministic
    assert recorded.priors.masks == f"import-gg:{(demo_dir / 'scene' / 'object_mask').resolve()}"
    links = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", report)
    for figure in ("priors/anchor_similarity.png", "semantic/gsfl.png", "semantic/loss.png", "geometry/training_curve.png"):
        assert figure in links
    overlays = [link for link in links if link.endswith("_overlay.png")]
    assert {Path(p).parent.name for p in overlays} == {"red_mug", "egg", "green_apple"}
    for rel in links:
        assert (demo_dir / rel).is_file(), rel
    assert "### lerf-ovs (test labelled frames" in report


def test_rerunning_the_demo_skips_every_stage(demo_dir, toy_spec):
    before = json.loads((demo_dir / "report.json").read_text())
    after = run_demo(demo_dir, toy_config(), spec=toy_spec, seed=0, progress=False)
    assert after["stages"] == before["stages"]
    assert after["semantic"]["miou"] == before["semantic"]["miou"]
    with pytest.raises(SadgsError, match="holds the demo of"):
        run_demo(demo_dir, toy_config(), spec=toy_spec, seed=1, progress=False)


def test_bench_shares_geometry_and_priors_and_aggregates_over_seeds(demo_dir, toy_spec):
    bench = demo_dir.parent
    geometry_seconds = RunFolder(demo_dir).manifest()["stages"]["geometry"]["seconds"]
    result = run_bench(bench, toy_config(), spec=toy_spec, seeds=1, variants=("SAD only", "SAD+GSFL"), progress=False)
    assert RunFolder(demo_dir).manifest()["stages"]["geometry"]["seconds"] == geometry_seconds  # not retrained
    summary = result["summary"]["spec"]
    for name in ("SAD only", "SAD+GSFL"):
        run = RunFolder(demo_dir / "variants" / name.lower().replace(" ", "_").replace("+", "_"))
        assert (run.root / "geometry").is_symlink() and run.is_complete("semantic")
        assert 0.0 <= summary[name]["miou"]["mean"] <= 1.0
        assert summary[name]["miou"]["std"] == 0.0 and summary[name]["miou"]["seeds"] == 1
        assert summary[name]["miou"]["per_seed"] == {"0": summary[name]["miou"]["mean"]}
    gsfl_flags = {name: json.loads((demo_dir / "variants" / slug / "semantic" / "metrics.json").read_text())["gsfl"]
                  for name, slug in (("SAD only", "sad_only"), ("SAD+GSFL", "sad_gsfl"))}
    assert gsfl_flags == {"SAD only": False, "SAD+GSFL": True}
    assert summary["SAD only"]["label_error_before"]["mean"] is None  # no GSFL, no relabelling to count
    assert summary["SAD only"]["gsfl_fixed_share"]["mean"] is None
    assert 0.0 <= summary["SAD+GSFL"]["gsfl_fixed_share"]["mean"] <= 1.0
    table = (bench / "bench.md").read_text()
    assert "| SAD only |" in table and "| SAD+GSFL |" in table
    with pytest.raises(SadgsError, match="unknown variant"):
        run_bench(bench, toy_config(), spec=toy_spec, seeds=1, variants=("SAD++",), progress=False)


def test_bench_table_mean_and_sample_std():
    metrics = (("miou", "mIoU"), ("loc_acc", "loc"), ("gsfl_fixed_share", "fixed"))
    per_seed = {"0": {"A": {"miou": 0.2, "loc_acc": 0.5, "gsfl_fixed_share": None}},
                "1": {"A": {"miou": 0.4, "loc_acc": 0.7, "gsfl_fixed_share": None}}}
    table, summary = bench_table(per_seed, ["A"], metrics)
    assert summary["A"]["miou"]["mean"] == pytest.approx(0.3)
    assert summary["A"]["miou"]["std"] == pytest.approx(np.std([0.2, 0.4], ddof=1))
    assert summary["A"]["miou"]["per_seed"] == {"0": 0.2, "1": 0.4}
    assert "| A | 30.0 ± 14.1 | 60.0 ± 14.1 | – |" in table


def test_bench_per_failure_mode_shares_the_seeds_geometry(demo_dir, toy_spec):
    bench = demo_dir.parent
    geometry_seconds = RunFolder(demo_dir).manifest()["stages"]["geometry"]["seconds"]
    result = run_bench(bench, toy_config(), spec=toy_spec, seeds=1, failures=("bleeding",), variants=("SAD+GSFL",),
                       progress=False)
    assert RunFolder(demo_dir).manifest()["stages"]["geometry"]["seconds"] == geometry_seconds  # not retrained
    mode = demo_dir / "failures" / "bleeding"
    assert (mode / "geometry").is_symlink() and (mode / "priors").is_dir() and not (mode / "priors").is_symlink()
    totals = json.loads((mode / "scene" / "noise_report.json").read_text())["totals"]
    assert totals["bleed_frames"] == round(0.5 * totals["frames"]) and totals["bled_px"] > 0
    assert totals["leak_frames"] == totals["switched_instances"] == totals["dropped_instances"] == totals["spurious_blobs"] == 0
    cell = RunFolder(mode / "variants" / "sad_gsfl")
    assert cell.is_complete("semantic") and cell.data_path() == (mode / "scene").resolve()
    numbers = result["per_seed"]["bleeding"]["0"]["SAD+GSFL"]
    truth = json.loads((cell.root / "semantic" / "gsfl_truth.json").read_text())["total"]
    assert numbers["gsfl_fixed_share"] == truth["fixed"] / truth["wrong"]
    assert numbers["gsfl_broken_share"] == truth["broken"] / truth["right"]
    assert numbers["wrong_on_background"] == truth["wrong_on_background"] / truth["wrong"] > 0  # bleeding onto the table
    assert result["failures"] == ["bleeding"] and result["summary"]["bleeding"]["SAD+GSFL"]["miou"]["seeds"] == 1
    assert (bench / "bench.png").is_file() and "## bleeding" in (bench / "bench.md").read_text()


def test_bench_refuses_an_unknown_failure_mode_in_one_line(tmp_path):
    import subprocess
    import sys

    done = subprocess.run([str(Path(sys.executable).with_name("sadgs")), "bench", "synthetic", "--out", str(tmp_path / "b"),
                           "--failures", "bleeding", "blur"], capture_output=True, text=True, timeout=120)
    assert done.returncode != 0
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "unknown failure mode 'blur' for --failures" in lines[0]
    assert not (tmp_path / "b").exists()


def test_variant_folder_links_the_base_stages(tmp_path):
    base = RunFolder(tmp_path / "base")
    for stage in ("geometry", "priors"):
        with base.stage(stage) as rec:
            (base.stage_dir(stage) / "out.txt").write_text(stage)
            rec.output(base.root / stage / "out.txt")
    base.set_data(tmp_path)
    base.save_config(demo_preset())
    run = variant_folder(base, "SAD+GSFL w/o gate 2")
    assert run.root.name == "sad_gsfl_w_o_gate_2"
    assert run.is_complete("geometry") and run.is_complete("priors") and not run.is_complete("semantic")
    assert run.data_path() == tmp_path.resolve()


def test_anchor_oracle_benchmark_scores_exact_anchor_maps(demo_dir):
    """benchmarks/anchor_oracle.py on the toy demo: one JSON line per background target, every query scored."""
    import subprocess
    import sys

    script = Path(__file__).resolve().parents[1] / "benchmarks" / "anchor_oracle.py"
    done = subprocess.run([sys.executable, str(script), str(demo_dir), "--frames", "all", "--backgrounds", "canonical-mean",
                           "background"], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    lines = [json.loads(line) for line in done.stdout.splitlines()]
    assert [line["background"] for line in lines] == ["canonical-mean", "background"]
    labelled = json.loads((demo_dir / "eval" / "lerf-ovs.json").read_text())["per_category"]
    for line in lines:
        assert set(line["per_query"]) >= set(labelled) and 0.0 < line["miou"] <= 100.0
