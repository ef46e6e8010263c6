"""A small variant of the default tabletop spec (few views, low resolution) so the synth tests stay fast."""

from __future__ import annotations

import copy
import hashlib
from pathlib import Path

import yaml

from sadgs.synthetic.spec import DEFAULT_SPEC, SceneSpec, spec_from_dict


def small_spec_dict(**overrides) -> dict:
    data = yaml.safe_load(DEFAULT_SPEC.read_text())
    data["image"].update(width=64, height=48, supersample=2)
    data["orbit"]["views"] = 24
    data["sparse"]["points"] = 400
    data["labels"]["min_area_px"] = 4
    for dotted, value in overrides.items():
        node = data
        *path, last = dotted.split("__")
        for key in path:
            node = node[key]
        node[last] = copy.deepcopy(value)
    return data


def small_spec(**overrides) -> SceneSpec:
    return spec_from_dict(small_spec_dict(**overrides))


def tree_hashes(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(root.rglob("*")) if p.is_file()}


_SCENES: dict[int, tuple[SceneSpec, Path]] = {}


def small_scene(tmp_path_factory, seed: int = 7) -> tuple[SceneSpec, Path]:
    """The small scene, generated once per test session (this module is imported once) and shared."""
    if seed not in _SCENES:
        from sadgs.synthetic import generate_scene

        spec = small_spec()
        out = tmp_path_factory.mktemp(f"synth_small_{seed}") / "scene"
        generate_scene(spec, seed, out, progress=False)
        _SCENES[seed] = (spec, out)
    return _SCENES[seed]
