"""`sadgs run`: stage order, skipping complete stages, resuming interrupted ones, redoing incomplete ones, bad input.

The stage entry points are replaced by recorders that write one output each (the stages have their own tests);
the evaluation step runs for real on a run folder whose semantic field is known."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent / "evaluation"))
from pipeline_eval_run import make_semantic_run, write_labels, write_scene  # noqa: E402

from sadgs.config import demo_preset  # noqa: E402
from sadgs.errors import SadgsError  # noqa: E402
from sadgs.pipeline.run import run_pipeline  # noqa: E402
from sadgs.runs import RunFolder  # noqa: E402


@pytest.fixture
def recorded(monkeypatch):
    """Replace geometry, priors and semantic by recorders; returns the list of (stage, resume) calls."""
    calls: list[tuple[str, bool]] = []

    def stage(run: RunFolder, name: str, resume: bool) -> None:
        calls.append((name, resume))
        with run.stage(name) as rec:
            out = run.stage_dir(name) / "output.txt"
            out.write_text(name)
            rec.output(out)

    def fake_geometry(data, out, data_cfg, cfg, *, resume=False, preset_name="paper", progress=True, **_):
        run = RunFolder(out)
        run.set_data(data)
        stage(run, "geometry", resume)

    def fake_priors(scene_path, run, cfg):
        stage(run, "priors", False)

    def fake_semantic(run_dir, semantic, *, resume=False, progress=True, **_):
        stage(RunFolder(run_dir), "semantic", resume)

    monkeypatch.setattr("sadgs.geometry.stage.run_geometry", fake_geometry)
    monkeypatch.setattr("sadgs.priors.stage.run_priors", fake_priors)
    monkeypatch.setattr("sadgs.semantic.stage.run_semantic", fake_semantic)
    monkeypatch.setattr("sadgs.priors.stage.check_specs", lambda cfg: None)
    return calls


def test_runs_stages_in_order_then_skips_them(tmp_path, recorded, capsys):
    scene = write_scene(tmp_path)
    ran = run_pipeline(scene, tmp_path / "run", demo_preset(), progress=False)
    assert recorded == [("geometry", False), ("priors", False), ("semantic", False)]
    assert list(ran) == ["geometry", "priors", "semantic"]
    assert run_pipeline(scene, tmp_path / "run", demo_preset(), progress=False) == {}
    assert len(recorded) == 3
    out = capsys.readouterr().out
    assert "[3/3] semantic: complete, skipped" in out
    assert (tmp_path / "run" / "report.md").is_file()
    assert set(json.loads((tmp_path / "run" / "report.json").read_text())["stages"]) == {"geometry", "priors", "semantic"}


def test_interrupted_stage_resumes_from_its_checkpoint(tmp_path, recorded):
    scene = write_scene(tmp_path)
    run = RunFolder(tmp_path / "run")
    run_pipeline(scene, run.root, demo_preset(), progress=False, stop_after="priors")
    assert [c[0] for c in recorded] == ["geometry", "priors"]
    run.mark("semantic", "interrupted")
    (run.stage_dir("semantic") / "checkpoint.pt").write_bytes(b"checkpoint")
    run_pipeline(scene, run.root, demo_preset(), progress=False)
    assert recorded[-1] == ("semantic", True)


def test_a_stage_whose_output_vanished_is_redone(tmp_path, recorded):
    scene = write_scene(tmp_path)
    run_pipeline(scene, tmp_path / "run", demo_preset(), progress=False)
    (tmp_path / "run" / "priors" / "output.txt").unlink()
    run_pipeline(scene, tmp_path / "run", demo_preset(), progress=False)
    assert [c[0] for c in recorded] == ["geometry", "priors", "semantic", "priors"]


def test_complete_stages_keep_their_recorded_config(tmp_path, recorded):
    scene = write_scene(tmp_path)
    run_pipeline(scene, tmp_path / "run", demo_preset(), progress=False)
    changed = demo_preset()
    changed.semantic.iterations = 7
    changed.data.downscale = 4
    run_pipeline(scene, tmp_path / "run", changed, progress=False)
    saved = RunFolder(tmp_path / "run").load_config()
    assert saved.semantic.iterations == demo_preset().semantic.iterations
    assert saved.data.downscale == 1


def test_bad_input_fails_before_any_stage(tmp_path, recorded):
    scene = write_scene(tmp_path)
    with pytest.raises(SadgsError, match="scene folder not found"):
        run_pipeline(tmp_path / "nowhere", tmp_path / "run", demo_preset(), progress=False)
    with pytest.raises(SadgsError, match="labels folder not found"):
        run_pipeline(scene, tmp_path / "run", demo_preset(), labels=tmp_path / "no_labels", progress=False)
    with pytest.raises(SadgsError, match="unknown protocol"):
        run_pipeline(scene, tmp_path / "run", demo_preset(), labels=tmp_path, protocol="nope", progress=False)
    assert recorded == []
    run_pipeline(scene, tmp_path / "run", demo_preset(), progress=False)
    other = write_scene(tmp_path / "other")
    with pytest.raises(SadgsError, match="this run was made from"):
        run_pipeline(other, tmp_path / "run", demo_preset(), progress=False)


def test_eval_step_runs_once_per_labels_and_frames(tmp_path, minilm_encoder):
    run_dir = make_semantic_run(tmp_path, minilm_encoder)
    labels = write_labels(tmp_path / "labels")
    scene = tmp_path / "scene"
    ran = run_pipeline(scene, run_dir, demo_preset(), labels=labels, progress=False)
    assert list(ran) == ["eval-lerf-ovs"]
    assert json.loads((run_dir / "report.json").read_text())["semantic"]["loc_acc"] == 1.0
    assert run_pipeline(scene, run_dir, demo_preset(), labels=labels, progress=False) == {}
    assert list(run_pipeline(scene, run_dir, demo_preset(), labels=labels, frames="test", progress=False)) == ["eval-lerf-ovs"]
    assert json.loads((run_dir / "eval" / "lerf-ovs.json").read_text())["summary"]["frames"] == 1


def test_demo_and_bench_commands_default_to_the_demo_preset():
    from sadgs.cli import _default_instance, _default_preset, _preset_from_argv
    from sadgs.config import paper_preset, preset
    from sadgs.pipeline.bench import BenchCommand
    from sadgs.pipeline.demo import DemoCommand
    from sadgs.pipeline.run import RunCommand

    assert _default_preset(DemoCommand) == _default_preset(BenchCommand) == "demo"
    assert _default_preset(RunCommand) == "paper"
    demo = _default_instance(DemoCommand, preset(_preset_from_argv([], _default_preset(DemoCommand))))
    assert demo.geometry == demo_preset().geometry and demo.semantic == demo_preset().semantic
    paper = _default_instance(DemoCommand, preset(_preset_from_argv(["--preset", "paper"], "demo")))
    assert paper.semantic.iterations == paper_preset().semantic.iterations
