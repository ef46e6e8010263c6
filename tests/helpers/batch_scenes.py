"""Tiny `sadgs synth` scenes for the batch tests: the shipped tabletop spec at 40×30 pixels and 10 views.

The spec is derived from the shipped one (not a copy), so it follows the spec format as it changes."""

from __future__ import annotations

from pathlib import Path

import yaml

TINY_ITERATIONS = {"geometry": {"iterations": 10}, "semantic": {"iterations": 10}}
"""Per-scene overrides that keep each tiny scene's run to seconds."""


def write_tiny_spec(path: Path) -> Path:
    """The tiny spec as a YAML file (what `sadgs synth --spec` reads)."""
    from sadgs.synthetic import DEFAULT_SPEC

    spec = yaml.safe_load(Path(DEFAULT_SPEC).read_text())
    spec["image"].update(width=40, height=30, supersample=1)
    spec["orbit"]["views"] = 10
    spec["sparse"]["points"] = 400
    spec["labels"]["min_area_px"] = 4
    spec.setdefault("tracker", {}).setdefault("reentry", {})["enabled"] = False
    path.write_text(yaml.safe_dump(spec))
    return path


def tiny_scene(spec: Path, seed: int, out: Path) -> Path:
    from sadgs.synthetic import generate_scene, load_spec

    generate_scene(load_spec(spec), seed, out, spec_path=spec, overwrite=True, progress=False)
    return out
