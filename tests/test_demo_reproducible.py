"""`sadgs demo` twice gives the same numbers: the demo preset's deterministic runtime sums the CPU kernel's
gradients in a fixed order, so two runs on the same machine and thread count agree bit for bit."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

pytestmark = pytest.mark.slow  # end-to-end runs: left out of the fast tier (-m "not slow")

SADGS = Path(sys.executable).with_name("sadgs")


def test_two_demo_runs_agree_bit_for_bit(tmp_path):
    from sadgs.synthetic import DEFAULT_SPEC

    spec = yaml.safe_load(Path(DEFAULT_SPEC).read_text())
    spec["image"].update(width=80, height=60, supersample=1)
    spec["orbit"]["views"] = 12
    spec["sparse"]["points"] = 1500
    spec.setdefault("tracker", {}).setdefault("reentry", {})["enabled"] = False
    spec_path = tmp_path / "small.yaml"
    spec_path.write_text(yaml.safe_dump(spec))
    runs = []
    for name in ("first", "second"):
        out = tmp_path / name
        result = subprocess.run(
            [str(SADGS), "demo", "--out", str(out), "--spec", str(spec_path), "--runtime.threads", "2",
             "--geometry.iterations", "60", "--geometry.densify.refine-start-iter", "20",
             "--geometry.densify.refine-every", "20", "--geometry.densify.refine-stop-iter", "50",
             "--semantic.iterations", "40"],
            capture_output=True, text=True, timeout=900)
        assert result.returncode == 0, result.stderr[-3000:]
        runs.append(out)
    first, second = (json.loads((run / "report.json").read_text()) for run in runs)
    assert first["semantic"] == second["semantic"] and first["geometry"] == second["geometry"]
    assert first["eval"] == second["eval"]
    for output in ("geometry/point_cloud.ply", "semantic/point_cloud.ply", "semantic/head.safetensors"):
        assert (runs[0] / output).read_bytes() == (runs[1] / output).read_bytes(), output
