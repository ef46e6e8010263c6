"""The one checked converter (`sadgs.typed`) and the run config it reads: a wrong type, an unknown value or an
unknown key in a run's config.json is a one-line error naming the key, through the installed command."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Optional, Tuple

import pytest

from sadgs.config import demo_preset
from sadgs.typed import SettingError, build, convert, update

SADGS = str(Path(sys.executable).parent / "sadgs")


@dataclass
class Inner:
    size: int = 3
    mode: Literal["a", "b"] = "a"


@dataclass
class Outer:
    name: str
    inner: Inner = field(default_factory=Inner)
    color: Tuple[float, float, float] = (0.0, 0.0, 0.0)
    tags: Tuple[str, ...] = ()
    path: Optional[Path] = None
    parts: Tuple[Inner, ...] = ()


def test_build_converts_nested_values_and_fills_defaults():
    built = build(Outer, {"name": "x", "inner": {"size": 5}, "color": [1, 0.5, 0], "tags": ["p", "q"],
                          "path": "a/b", "parts": [{"mode": "b"}]})
    assert built == Outer("x", Inner(5, "a"), (1.0, 0.5, 0.0), ("p", "q"), Path("a/b"), (Inner(3, "b"),))
    assert isinstance(built.color[0], float)


@pytest.mark.parametrize("data, message", [
    ({}, "name: missing"),
    ({"name": 3}, "name: 3 is not a string"),
    ({"name": "x", "colour": [0, 0, 0]}, "colour: unknown key (known: name, inner, color, tags, path, parts)"),
    ({"name": "x", "inner": {"size": "big"}}, "inner.size: 'big' is not an integer"),
    ({"name": "x", "inner": {"size": True}}, "inner.size: True is not an integer"),
    ({"name": "x", "inner": {"mode": "c"}}, "inner.mode: 'c' is not one of a, b"),
    ({"name": "x", "inner": 4}, "inner: 4 is not a mapping"),
    ({"name": "x", "color": [1, 1]}, "color: [1, 1] is not a list of 3 numbers"),
    ({"name": "x", "tags": ["p", 2]}, "tags[1]: 2 is not a string"),
    ({"name": "x", "path": 7}, "path: 7 is not a path or null"),
    ({"name": "x", "parts": [{"size": 1.5}]}, "parts[0].size: 1.5 is not an integer"),
])
def test_build_names_the_key_of_a_bad_value(data, message):
    with pytest.raises(SettingError) as caught:
        build(Outer, data)
    assert str(caught.value) == message


def test_update_changes_only_the_given_keys_and_resolves_paths_against_a_base(tmp_path):
    base = Outer("x", Inner(7, "b"))
    changed = update(base, {"inner": {"size": 2}, "path": "data"}, "defaults", tmp_path)
    assert changed == Outer("x", Inner(2, "b"), path=(tmp_path / "data").resolve())
    with pytest.raises(SettingError, match=r"^defaults\.inner\.sise: unknown key"):
        update(base, {"inner": {"sise": 2}}, "defaults")


def test_convert_refuses_a_type_it_does_not_know():
    with pytest.raises(TypeError, match="no conversion"):
        convert(1, complex, "x")


def _run_folder(tmp_path: Path, edit) -> Path:
    from sadgs.run_folder import RunFolder

    run = RunFolder(tmp_path / "run")
    run.save_config(demo_preset())
    recorded = json.loads(run.config_path.read_text())
    edit(recorded)
    run.config_path.write_text(json.dumps(recorded))
    return run.root


@pytest.mark.parametrize("edit, message", [
    (lambda c: c["semantic"].update(iterations="600"), "semantic.iterations: '600' is not an integer"),
    (lambda c: c["semantic"]["gsfl"].update(depth_term="relatve"), "semantic.gsfl.depth_term: 'relatve' is not one of absolute, relative"),
    (lambda c: c["decoding"].update(temprature=1.0), "decoding.temprature: unknown key (known: temperature,"),
    (lambda c: c["runtime"].update(deterministic="yes"), "runtime.deterministic: 'yes' is not true or false"),
])
def test_a_bad_run_config_is_one_line_naming_the_key(tmp_path, edit, message):
    run = _run_folder(tmp_path, edit)
    done = subprocess.run([SADGS, "eval", str(run)], capture_output=True, text=True, timeout=120)
    assert done.returncode == 2, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and str(run / "config.json") in lines[0] and message in lines[0], done.stderr
