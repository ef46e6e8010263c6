"""The batch manifest is checked before any work: whole-batch problems are one-line errors (exit 2), a broken
scene is failed with its message and the others stay runnable; flags that cannot be honoured are refused."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml

from helpers.batch_scenes import tiny_scene, write_tiny_spec

from sadgs.cli import main
from sadgs.errors import SadgsError
from sadgs.pipeline.batch_manifest import load_manifest


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("manifest_scene")
    return tiny_scene(write_tiny_spec(root / "tiny.yaml"), 0, root / "scene")


def manifest_file(tmp_path: Path, content: object) -> Path:
    path = tmp_path / "batch.yaml"
    path.write_text(content if isinstance(content, str) else yaml.safe_dump(content))
    return path


def run_cli(args: list[str], capsys) -> tuple[int, str]:
    with pytest.raises(SystemExit) as exited:
        main(["batch", *map(str, args)])
    return exited.value.code, capsys.readouterr().err


def test_defaults_and_overrides_build_each_scene_config(scene, tmp_path):
    (tmp_path / "labels").mkdir()
    manifest = load_manifest(manifest_file(tmp_path, {
        "defaults": {"preset": "demo", "queries": ["red mug"], "protocol": "3d-ovs", "geometry": {"iterations": 50},
                     "semantic": {"gsfl": {"enabled": False}}},
        "scenes": [
            {"name": "synthetic", "data": str(scene)},
            {"name": "labelled", "data": str(scene), "labels": "labels", "frames": "train", "queries": ["plate", "egg"],
             "overrides": {"geometry": {"iterations": 7, "background": [1, 1, 1]}, "decoding": {"temperature": 2}}},
        ]}))
    synthetic, labelled = manifest.scenes
    assert synthetic.error is None and labelled.error is None
    assert synthetic.cfg.preset == "demo" and synthetic.cfg.geometry.iterations == 50
    assert synthetic.cfg.semantic.gsfl.enabled is False and synthetic.cfg.semantic.iterations == 600
    assert synthetic.queries == ("red mug",)
    # a sadgs synth scene is scored on its own labels, held-out views, LERF-OVS
    assert synthetic.cfg.evaluation.labels == scene / "label" / "tabletop"
    assert (synthetic.cfg.evaluation.protocol, synthetic.cfg.evaluation.frames) == ("lerf-ovs", "test")
    assert labelled.cfg.evaluation.labels == tmp_path / "labels"  # relative to the manifest's folder
    assert (labelled.cfg.evaluation.protocol, labelled.cfg.evaluation.frames) == ("3d-ovs", "train")
    assert labelled.cfg.geometry.iterations == 7 and labelled.cfg.geometry.background == (1.0, 1.0, 1.0)
    assert labelled.cfg.decoding.temperature == 2.0 and isinstance(labelled.cfg.decoding.temperature, float)
    assert labelled.queries == ("plate", "egg")


@pytest.mark.parametrize("entry, message", [
    ({"name": "a", "data": "missing"}, "scenes[0] (a): data {tmp}/missing: scene folder not found (fix its data path in the manifest)"),
    ({"name": "a", "data": "{scene}", "labels": "nolabels"}, "scenes[0] (a): labels {tmp}/nolabels: folder not found"),
    ({"name": "a", "data": "{scene}", "lables": "x"}, "scenes[0] (a).lables: unknown key (scene keys: name, data, labels"),
    ({"data": "{scene}"}, "scenes[0] (#0): no name"),
    ({"name": "a"}, "scenes[0] (a): no data"),
    ({"name": "a b", "data": "{scene}"}, "scenes[0] (a b): name 'a b' is not a folder name"),
    ({"name": "a", "data": "{scene}", "overrides": {"geometry": {"iteratons": 5}}},
     "scenes[0] (a).overrides.geometry.iteratons: unknown key (known: iterations,"),
    ({"name": "a", "data": "{scene}", "overrides": {"geometry": {"iterations": "many"}}},
     "scenes[0] (a).overrides.geometry.iterations: 'many' is not an integer"),
    ({"name": "a", "data": "{scene}", "overrides": {"geometry": {"background": [1, 1]}}},
     "scenes[0] (a).overrides.geometry.background: [1, 1] is not a list"),
    ({"name": "a", "data": "{scene}", "overrides": {"evaluation": {"frames": "all"}}},
     "scenes[0] (a).overrides.evaluation: not a config section"),
    ({"name": "a", "data": "{scene}", "protocol": "lerf"}, "scenes[0] (a).protocol: 'lerf' is not one of lerf-ovs,"),
    ({"name": "a", "data": "{scene}", "queries": "red mug"}, "scenes[0] (a).queries: expected a list of texts"),
    ({"name": "a", "data": "{scene}", "queries": [" "]}, "scenes[0] (a).queries: empty query"),
])
def test_a_broken_scene_is_failed_with_its_message_and_the_others_stay(scene, tmp_path, entry, message):
    entry = json.loads(json.dumps(entry).replace("{scene}", str(scene)))
    manifest = load_manifest(manifest_file(tmp_path, {"scenes": [entry, {"name": "ok", "data": str(scene)}]}))
    broken, ok = manifest.scenes
    assert broken.error is not None and broken.error.startswith(message.replace("{tmp}", str(tmp_path))), broken.error
    assert ok.error is None and ok.data == scene


@pytest.mark.parametrize("content, message", [
    ("scenes: [ {name: a", "not valid YAML"),
    ({"scenes": []}, "no scenes (a manifest lists `scenes: [{name: a, data: path/to/a}, ...]`)"),
    ({"scene": [{"name": "a", "data": "."}]}, "no scenes"),
    ({"scenes": [{"name": "a", "data": "."}], "default": {}}, "unknown key 'default' (a manifest has defaults and scenes)"),
    ({"defaults": {"preset": "fast"}, "scenes": [{"name": "a", "data": "."}]}, "unknown preset 'fast'"),
    ({"defaults": {"geometri": {}}, "scenes": [{"name": "a", "data": "."}]}, "defaults.geometri: not a config section"),
    ({"defaults": {"frames": "some"}, "scenes": [{"name": "a", "data": "."}]}, "defaults.frames: 'some' is not one of all, train, test"),
    ({"scenes": [{"name": "a", "data": "."}, {"name": "a", "data": "."}]}, "two scenes are named 'a'"),
])
def test_whole_batch_problems_are_one_line_errors(tmp_path, capsys, content, message):
    path = manifest_file(tmp_path, content)
    with pytest.raises(SadgsError, match=None) as raised:
        load_manifest(path)
    assert str(raised.value).startswith(str(path)) and message in str(raised.value)
    code, err = run_cli([path, "--out", tmp_path / "out"], capsys)
    assert code == 2 and err.count("\n") == 1 and err.startswith("sadgs: error: ") and message in err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("flags, message", [
    (["--max-parallel", "2"], "--max-parallel 2: scenes run one after another without --ray"),
    (["--retries", "-1"], "--retries -1: must be 0 or more"),
    (["--cpus-per-scene", "0"], "--cpus-per-scene 0: must be at least 1"),
    (["--cpus-per-scene", "2"], "--cpus-per-scene 2: reserves cores for Ray tasks (pass --ray"),
    (["--ray", "127.0.0.1"], "--ray 127.0.0.1: not local, auto or a cluster address HOST:PORT"),
    (["--ray", "127.0.0.1:9"], "--ray 127.0.0.1:9: nothing answers there"),
])
def test_flags_that_cannot_be_honoured_are_refused(scene, tmp_path, capsys, flags, message):
    path = manifest_file(tmp_path, {"scenes": [{"name": "a", "data": str(scene)}]})
    code, err = run_cli([path, "--out", tmp_path / "out", *flags], capsys)
    assert code == 2 and message in err and err.count("\n") == 1
    assert not (tmp_path / "out" / "a").exists()


def test_a_run_folder_is_not_a_batch_folder(scene, tmp_path, capsys):
    from sadgs.config import demo_preset
    from sadgs.run_folder import RunFolder

    RunFolder(tmp_path / "run").save_config(demo_preset())
    path = manifest_file(tmp_path, {"scenes": [{"name": "a", "data": str(scene)}]})
    code, err = run_cli([path, "--out", tmp_path / "run"], capsys)
    assert code == 2 and "is a run folder, not a batch folder (pass another --out)" in err


def test_the_documented_lerf_ovs_manifest_is_valid_but_for_its_placeholder_paths(tmp_path):
    import re

    page = (Path(__file__).resolve().parents[2] / "docs" / "batch.md").read_text()
    block = next(b for b in re.findall(r"```yaml\n(.*?)```", page, re.S) if "lerf_ovs" in b)
    manifest = load_manifest(manifest_file(tmp_path, block))
    assert [s.name for s in manifest.scenes] == ["figurines", "ramen", "teatime", "waldo_kitchen"]
    for entry in manifest.scenes:
        assert entry.error == (f"{entry.where}: data /data/lerf_ovs/{entry.name}: scene folder not found "
                               "(fix its data path in the manifest)")
