"""docs/results pages regenerate from a bench's JSON: `benchmarks/results_page.py` on a small bench.json."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from sadgs.pipeline.bench_results import METRICS, bench_table

SCRIPT = Path(__file__).resolve().parents[2] / "benchmarks" / "results_page.py"
MACHINE = {"cpu": "Test CPU 9000", "cores": 2, "load_1min": 0.5}


def small_bench(folder: Path, provenance: bool = True) -> Path:
    """A two-seed, one-mode bench.json as `sadgs bench` writes it, with made-up cell numbers."""
    cell = {key: None for key, _ in METRICS}
    per_seed = {"0": {"SAD only": {**cell, "miou": 0.70, "loc_acc": 0.9},
                      "lift+GSFL adaptive": {**cell, "miou": 0.74, "loc_acc": 0.95, "gsfl_fixed_share": 0.80}},
                "1": {"SAD only": {**cell, "miou": 0.72, "loc_acc": 0.8},
                      "lift+GSFL adaptive": {**cell, "miou": 0.76, "loc_acc": 0.85, "gsfl_fixed_share": 0.84}}}
    variants = ["SAD only", "lift+GSFL adaptive"]
    result = {"seeds": 2, "failures": ["bleeding"], "variants": variants, "failed": {},
              "summary": {"bleeding": bench_table(per_seed, variants)[1]}, "per_seed": {"bleeding": per_seed}}
    if provenance:
        result["provenance"] = {"commit": "abc1234", "command": "sadgs bench synthetic --out DIR --seeds 2",
                                "machine_start": MACHINE, "machine_end": {**MACHINE, "load_1min": 2.0}, "seconds": 600.0}
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "bench.json").write_text(json.dumps(result))
    return folder


def run_script(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), *map(str, args)], capture_output=True, text=True, timeout=120)


def test_the_page_is_the_benchs_numbers_under_its_command_commit_and_machine(tmp_path):
    bench = small_bench(tmp_path / "bench")
    page = tmp_path / "docs" / "adaptive.md"
    page.parent.mkdir()
    done = run_script(bench, page, "--title", "Adaptive gates", "--intro", "What the gates do.")
    assert done.returncode == 0, done.stderr
    text = page.read_text()
    assert text.startswith("# Adaptive gates\n\nWhat the gates do.\n")
    assert "    sadgs bench synthetic --out DIR --seeds 2\n" in text
    assert "at commit abc1234 on Test CPU 9000, 2 cores, 1-minute load 0.5 at the start and 2.0 at the end" in text
    assert "## sadgs bench synthetic (2 seeds" in text and "### bleeding" in text
    # mean ± sample std over the two seeds, in %
    assert "| SAD only | 71.0 ± 1.4 | 85.0 ± 7.1 | – |" in text
    assert "| lift+GSFL adaptive | 75.0 ± 1.4 | 90.0 ± 7.1 | 82.0 ± 2.8 |" in text
    assert "![bench](adaptive.png)" in text


def test_a_bench_without_provenance_or_json_is_a_one_line_error(tmp_path):
    old = small_bench(tmp_path / "old", provenance=False)
    done = run_script(old, tmp_path / "page.md", "--title", "t")
    assert done.returncode == 2 and "no provenance" in done.stderr and len(done.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "page.md").exists()
    done = run_script(tmp_path / "missing", tmp_path / "page.md", "--title", "t")
    assert done.returncode == 2 and "no bench.json" in done.stderr
    (old / "bench.json").write_text("{not json")
    done = run_script(old, tmp_path / "page.md", "--title", "t")
    assert done.returncode == 2 and "not valid JSON" in done.stderr and len(done.stderr.strip().splitlines()) == 1


def test_paired_differences_are_per_seed_with_their_range(tmp_path):
    bench = small_bench(tmp_path / "bench")
    page = tmp_path / "page.md"
    done = run_script(bench, page, "--title", "t", "--paired", "SAD only=lift+GSFL adaptive")
    assert done.returncode == 0, done.stderr
    text = page.read_text()
    assert "| failure mode | variant − baseline | seed 0 | seed 1 | min | max |" in text
    assert "| bleeding | lift+GSFL adaptive − SAD only | +4.00 | +4.00 | +4.00 | +4.00 |" in text
    done = run_script(bench, page, "--title", "t", "--paired", "SAD only=lift")
    assert done.returncode == 2 and "'lift', which this bench did not run" in done.stderr
