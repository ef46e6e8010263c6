"""The manifest of `sadgs batch`: a YAML list of scenes with shared defaults, checked before any work.

    defaults:                      # optional; applies to every scene
      preset: demo                 # paper | offline | demo (default paper)
      queries: [red mug, plate]    # texts queried after training
      protocol: lerf-ovs           # how scenes with labels are scored
      frames: all                  # all | train | test
      priors: {masks: "sam2:/ckpt/sam2.1_hiera_large.pt", describer: "qwen3-vl:/models/Qwen3-VL-8B"}
      geometry: {iterations: 30000}  # any config section (as in RUN/config.json), nested
    scenes:
      - name: figurines            # the run folder DIR/figurines
        data: /data/figurines      # capture folder
        labels: /data/label/figurines   # optional: scored with `protocol`
        protocol: lerf-ovs         # optional, per scene
        frames: test               # optional, per scene
        queries: [the rubber duck] # optional, replaces the defaults' queries
        overrides: {semantic: {iterations: 10000}}   # optional config sections, nested

Relative paths are read from the manifest's folder. A synthetic scene written by `sadgs synth` (a folder with
synth.json) is scored, without `labels`, on its own LERF-OVS labels on the held-out views, like `sadgs demo`
(the defaults' protocol and frames are for real labels; the scene's own `protocol`/`frames` still apply).
A manifest that cannot be read, an unknown top-level or defaults key, or two scenes with one name stop the
batch (one-line error). A problem in one scene (an unknown key or setting, a value of the wrong type, a
missing data or labels folder) marks that scene failed with its message; the others go on.
"""

from __future__ import annotations

import dataclasses
import re
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

from sadgs.config import SECTION_NAMES, PipelineConfig, preset
from sadgs.errors import SadgsError, input_error
from sadgs.io import read_yaml
from sadgs.typed import SettingError, convert, update

TOP_KEYS = ("defaults", "scenes")
RUN_KEYS = ("preset", "queries", "protocol", "frames")
"""Keys of `defaults` other than config sections."""
SCENE_KEYS = ("name", "data", "labels", "protocol", "frames", "queries", "overrides")
NAME_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")
"""A scene name is its run folder's name: letters, digits, '.', '_' and '-'."""


@dataclass
class SceneEntry:
    """One scene of a manifest: what `sadgs run` gets (data, config, queries), or why it cannot run."""

    name: str
    index: int
    data: Optional[Path] = None
    cfg: Optional[PipelineConfig] = None
    queries: tuple[str, ...] = ()
    error: Optional[str] = None
    """Set when the scene's entry is invalid: the scene is marked failed with this message, never started."""

    @property
    def where(self) -> str:
        return f"scenes[{self.index}] ({self.name})"


@dataclass
class Manifest:
    path: Path
    scenes: list[SceneEntry] = field(default_factory=list)


def _checked(value: Any, tp: Any, where: str, base: Path) -> Any:
    """`value` from YAML as the config field's type `tp` wants it; a mismatch is a one-line error."""
    try:
        return convert(value, tp, where, base)
    except SettingError as exc:
        raise SadgsError(str(exc)) from None


def _sections(cfg: PipelineConfig, mapping: dict[str, Any], where: str, base: Path) -> PipelineConfig:
    for section, settings in mapping.items():
        if section not in SECTION_NAMES or section == "evaluation":
            raise SadgsError(f"{where}.{section}: not a config section (sections: "
                             f"{', '.join(s for s in SECTION_NAMES if s != 'evaluation')}; labels, protocol and "
                             "frames are scene keys)")
        try:
            cfg = dataclasses.replace(cfg, **{section: update(getattr(cfg, section), settings, f"{where}.{section}", base)})
        except SettingError as exc:
            raise SadgsError(str(exc)) from None
    return cfg


def _queries(value: Any, where: str) -> tuple[str, ...]:
    from sadgs.query.field import check_query

    if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
        raise SadgsError(f"{where}: expected a list of texts, got {value!r}")
    try:
        return tuple(check_query(v) for v in value)
    except SadgsError as exc:
        raise SadgsError(f"{where}: {exc}") from None


def _path(value: Any, where: str, base: Path) -> Path:
    if not isinstance(value, str) or not value:
        raise SadgsError(f"{where}: expected a folder path, got {value!r}")
    path = Path(value).expanduser()
    return path if path.is_absolute() else (base / path).resolve()


def synthetic_labels(data: Path) -> Optional[Path]:
    """The LERF-OVS labels a `sadgs synth` scene carries (DIR/label/<scene>), or None for a real capture."""
    from sadgs.io import read_json
    from sadgs.synthetic.generate import MARKER

    if not (data / MARKER).is_file():
        return None
    return data / "label" / read_json(data / MARKER)["scene"]


def _scene(raw: Any, index: int, base_cfg: PipelineConfig, defaults: dict[str, Any], base: Path) -> SceneEntry:
    name = raw.get("name") if isinstance(raw, dict) else None
    entry = SceneEntry(name=name if isinstance(name, str) else f"#{index}", index=index)
    if not isinstance(raw, dict):
        entry.error = f"{entry.where}: expected a mapping with name and data, got {raw!r}"
        return entry
    try:
        unknown = [k for k in raw if k not in SCENE_KEYS]
        if unknown:
            raise SadgsError(f"{entry.where}.{unknown[0]}: unknown key (scene keys: {', '.join(SCENE_KEYS)})")
        if not isinstance(name, str):
            raise SadgsError(f"{entry.where}: no name (the name of its run folder)")
        if "data" not in raw:
            raise SadgsError(f"{entry.where}: no data (the capture folder)")
        data = _path(raw["data"], f"{entry.where}.data", base)
        if not data.is_dir():
            raise SadgsError(f"{entry.where}: data {data}: scene folder not found (fix its data path in the manifest)")
        cfg = _sections(base_cfg, raw.get("overrides") or {}, f"{entry.where}.overrides", base)
        labels = None
        if raw.get("labels") is not None:
            labels = _path(raw["labels"], f"{entry.where}.labels", base)
            if not labels.is_dir():
                raise SadgsError(f"{entry.where}: labels {labels}: folder not found (fix its labels path in the manifest)")
        synthetic = synthetic_labels(data) if labels is None else None
        evaluation = cfg.evaluation
        if synthetic is not None:
            evaluation = dataclasses.replace(evaluation, labels=synthetic, protocol="lerf-ovs", frames="test")
        elif labels is not None:
            evaluation = dataclasses.replace(evaluation, labels=labels)
        for key in ("protocol", "frames"):
            value = raw.get(key, defaults.get(key) if synthetic is None else None)
            if value is not None:
                hint = typing.get_type_hints(type(evaluation))[key]
                evaluation = dataclasses.replace(evaluation, **{key: _checked(value, hint, f"{entry.where}.{key}", base)})
        entry.cfg = dataclasses.replace(cfg, evaluation=evaluation)
        queries = raw.get("queries", defaults.get("queries"))
        entry.queries = _queries(queries, f"{entry.where}.queries") if queries is not None else ()
        entry.data = data
    except SadgsError as exc:
        entry.error = str(exc)
    return entry


def load_manifest(path: Path) -> Manifest:
    """Read and check a manifest; whole-batch problems raise, a scene's own problems go into its `error`."""
    path = Path(path)
    raw = read_yaml(path, "manifest", "pass a YAML file with `scenes: [{name, data}, ...]`")
    if not isinstance(raw, dict) or not isinstance(raw.get("scenes"), list) or not raw["scenes"]:
        raise input_error(path, "no scenes", "a manifest lists `scenes: [{name: a, data: path/to/a}, ...]`")
    unknown = [k for k in raw if k not in TOP_KEYS]
    if unknown:
        raise input_error(path, f"unknown key {unknown[0]!r}", f"a manifest has {' and '.join(TOP_KEYS)}")
    defaults = raw.get("defaults") or {}
    if not isinstance(defaults, dict):
        raise input_error(path, f"defaults: expected a mapping, got {defaults!r}")
    base = path.resolve().parent
    try:
        cfg = preset(defaults.get("preset", "paper"))
        cfg = _sections(cfg, {k: v for k, v in defaults.items() if k not in RUN_KEYS}, "defaults", base)
        if defaults.get("queries") is not None:
            _queries(defaults["queries"], "defaults.queries")
        for key in ("protocol", "frames"):
            if defaults.get(key) is not None:
                _checked(defaults[key], typing.get_type_hints(type(cfg.evaluation))[key], f"defaults.{key}", base)
    except SadgsError as exc:
        raise SadgsError(f"{path}: {exc} (fix the manifest's defaults)") from None
    manifest = Manifest(path=path.resolve())
    for index, scene in enumerate(raw["scenes"]):
        manifest.scenes.append(_scene(scene, index, cfg, defaults, base))
    names = [s.name for s in manifest.scenes]
    for entry in manifest.scenes:
        if NAME_PATTERN.match(entry.name) and names.count(entry.name) > 1:
            raise input_error(path, f"two scenes are named {entry.name!r}", "each scene's name is its run folder")
        if not NAME_PATTERN.match(entry.name) and entry.error is None:
            entry.error = (f"{entry.where}: name {entry.name!r} is not a folder name "
                           "(letters, digits, '.', '_' and '-')")
    return manifest
