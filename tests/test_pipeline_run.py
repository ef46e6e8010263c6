"""`sadgs run`: stage order, skipping complete stages, resuming interrupted ones, redoing incomplete ones, the
recorded config of complete stages, bad input — with the real stages on a toy synthetic scene.

Nothing of the pipeline is replaced: geometry, priors (the scene's own simulated tracker masks and
descriptions, found by the `auto` specs) and semantic train for real at 10 iterations on a 40×30 capture of
10 views; an interruption is a KeyboardInterrupt raised by the stages' own `on_step` hook, which leaves the
stage `interrupted` with its real checkpoint. One complete run is made per module and copied by the tests
that change it. The evaluation and query steps run on a hand-built run whose answers are known."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import pytest
import torch

from helpers.pipeline_eval_run import make_semantic_run, write_labels, write_scene

from sadgs.config import EvaluationConfig, PipelineConfig, RuntimeConfig, demo_preset
from sadgs.errors import SadgsError
from sadgs.pipeline.run import check_free_disk, run_pipeline
from sadgs.run_folder import RUN_FORMAT, RunFolder
from sadgs.runtime import start_runtime

ITERATIONS = 10
STAGES = ["geometry", "priors", "semantic"]


def tiny_config() -> PipelineConfig:
    """The demo preset (deterministic runtime) at 10 geometry and 10 semantic iterations."""
    cfg = demo_preset()
    return dataclasses.replace(
        cfg,
        geometry=dataclasses.replace(cfg.geometry, iterations=ITERATIONS),
        semantic=dataclasses.replace(cfg.semantic, iterations=ITERATIONS),
    )


@pytest.fixture(scope="module")
def toy_scene_reentry() -> bool:
    """`toy_scene` (tests/conftest.py) without the tracker's re-entry failure."""
    return False


@pytest.fixture(scope="module")
def complete(tmp_path_factory, toy_scene) -> tuple[Path, dict[str, float], str]:
    """One uninterrupted run of every stage: (run folder, what run_pipeline returned, what it printed)."""
    import contextlib
    import io

    out = tmp_path_factory.mktemp("complete") / "run"
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        ran = run_pipeline(toy_scene, out, tiny_config(), progress=False)
    return out, ran, printed.getvalue()


def copy_of(complete_run: Path, tmp_path: Path) -> RunFolder:
    """A copy of the complete run (its outputs are recorded relative to the run folder, its scene absolutely)."""
    shutil.copytree(complete_run, tmp_path / "run", symlinks=True)
    return RunFolder(tmp_path / "run")


def said(capsys) -> list[str]:
    """The `sadgs run:` lines printed since the last call."""
    return [line for line in capsys.readouterr().out.splitlines() if line.startswith("sadgs run:")]


def test_runs_the_real_stages_in_order_then_skips_them(complete, toy_scene, capsys):
    out, ran, printed = complete
    assert list(ran) == STAGES and all(seconds > 0 for seconds in ran.values())
    lines = [line for line in printed.splitlines() if line.startswith("sadgs run:")]
    assert lines[0].startswith("sadgs run: device cpu") and lines[0].endswith("deterministic")
    assert [line.split(": ", 1)[1] for line in lines[1::2]] == ["[1/3] geometry: running", "[2/3] priors: running",
                                                                 "[3/3] semantic: running"]
    run = RunFolder(out)
    stages = run.manifest()["stages"]
    assert all(run.is_complete(name) for name in STAGES)
    assert stages["geometry"]["finished"] <= stages["priors"]["started"] <= stages["priors"]["finished"] <= stages["semantic"]["started"]
    assert stages["geometry"]["metrics"]["iterations"] == ITERATIONS
    assert json.loads((out / "semantic" / "metrics.json").read_text())["iterations"] == ITERATIONS
    assert run.data_path() == toy_scene.resolve()
    # config.json: the format, the preset, and the priors' `auto` specs resolved to the capture's own files
    recorded = json.loads(run.config_path.read_text())
    assert recorded["run_format"] == RUN_FORMAT and recorded["preset"] == "demo"
    assert recorded["priors"]["masks"] == f"import-gg:{toy_scene.resolve() / 'object_mask'}"
    assert recorded["priors"]["describer"] == f"file:{toy_scene.resolve() / 'descriptions.json'}"
    assert run.load_config().runtime.deterministic
    assert (out / "report.md").read_text().startswith("# sadgs run: run")
    assert set(json.loads((out / "report.json").read_text())["stages"]) == set(STAGES)

    manifest = run.config_path.read_text(), run.manifest_path.read_text()
    assert run_pipeline(toy_scene, out, tiny_config(), progress=False) == {}
    assert [line.split(": ", 1)[1] for line in said(capsys)[1:]] == [
        "[1/3] geometry: complete, skipped", "[2/3] priors: complete, skipped", "[3/3] semantic: complete, skipped"]
    assert (run.config_path.read_text(), run.manifest_path.read_text()) == manifest


def test_interrupted_stages_resume_from_their_checkpoints(complete, toy_scene, tmp_path, capsys):
    """Geometry and then semantic interrupted halfway by their `on_step` hook; `sadgs run` continues each from
    its checkpoint, and with the deterministic runtime the result is the uninterrupted run's."""
    from sadgs.geometry.stage import run_geometry
    from sadgs.semantic.stage import run_semantic

    reference = complete[0]
    cfg = tiny_config()
    runtime = start_runtime(cfg.runtime)
    run = RunFolder(tmp_path / "run")

    def stop_at(step: int):
        def hook(current: int) -> None:
            if current == step:
                raise KeyboardInterrupt

        return hook

    with pytest.raises(KeyboardInterrupt):
        run_geometry(toy_scene, run.root, cfg, runtime, on_step=stop_at(4), progress=False)
    assert run.stage_status("geometry") == "interrupted"
    assert torch.load(run.root / "geometry" / "checkpoint.pt", weights_only=True)["step"] == 4
    capsys.readouterr()
    assert list(run_pipeline(toy_scene, run.root, cfg, progress=False, stop_after="priors")) == ["geometry", "priors"]
    steps = [line.split(": ", 1)[1] for line in said(capsys)[1:]]
    assert [step.split(" in ")[0] for step in steps] == [
        "[1/3] geometry: resuming", "[1/3] geometry: done", "[2/3] priors: running", "[2/3] priors: done"]
    resumed = torch.load(run.root / "geometry" / "checkpoint.pt", weights_only=True)
    straight = torch.load(reference / "geometry" / "checkpoint.pt", weights_only=True)
    assert resumed["step"] == straight["step"] == ITERATIONS
    for key, value in straight["params"].items():
        torch.testing.assert_close(resumed["params"][key], value, atol=1e-5, rtol=1e-5)
    assert run.stage_status("semantic") is None

    with pytest.raises(KeyboardInterrupt):
        run_semantic(run.root, cfg.semantic, runtime, on_step=stop_at(4), progress=False)
    assert run.stage_status("semantic") == "interrupted" and (run.root / "semantic" / "checkpoint.pt").is_file()
    capsys.readouterr()
    assert list(run_pipeline(toy_scene, run.root, cfg, progress=False)) == ["semantic"]
    assert "sadgs run: [3/3] semantic: resuming" in said(capsys)
    assert run.is_complete("semantic")
    assert (run.root / "semantic" / "loss.csv").read_text() == (reference / "semantic" / "loss.csv").read_text()


def test_an_incomplete_stage_is_redone(complete, toy_scene, tmp_path, capsys):
    run = copy_of(complete[0], tmp_path)
    (run.root / "priors" / "anchors.safetensors").unlink()  # an output vanished: the stage is not complete
    assert not run.is_complete("priors")
    # the semantic field was made from the old anchors: it is made again from the new ones
    assert list(run_pipeline(toy_scene, run.root, tiny_config(), progress=False)) == ["priors", "semantic"]
    assert "sadgs run: [2/3] priors: running" in said(capsys)
    assert run.is_complete("priors") and (run.root / "priors" / "anchors.safetensors").is_file()

    # a failed stage starts over even though its checkpoint is there (only running/interrupted ones resume)
    run.mark("semantic", "failed")
    assert (run.root / "semantic" / "checkpoint.pt").is_file()
    assert list(run_pipeline(toy_scene, run.root, tiny_config(), progress=False)) == ["semantic"]
    assert "sadgs run: [3/3] semantic: running" in said(capsys)
    # an interrupted stage without its checkpoint cannot resume: it is redone from the start
    run.mark("geometry", "interrupted")
    (run.root / "geometry" / "checkpoint.pt").unlink()
    assert list(run_pipeline(toy_scene, run.root, tiny_config(), progress=False, stop_after="geometry")) == ["geometry"]
    assert "sadgs run: [1/3] geometry: running" in said(capsys)
    assert run.is_complete("geometry")
    assert torch.load(run.root / "geometry" / "checkpoint.pt", weights_only=True)["step"] == ITERATIONS


def test_a_changed_setting_of_a_complete_stage_is_refused_not_ignored(complete, toy_scene, tmp_path):
    run = copy_of(complete[0], tmp_path)
    recorded = run.load_config()
    for section, field_name, value in (("semantic", "iterations", 7), ("data", "downscale", 2),
                                       ("priors", "views_per_track", 3)):
        changed = tiny_config()
        setattr(getattr(changed, section), field_name, value)
        with pytest.raises(SadgsError, match=f"{section}.{field_name}") as error:
            run_pipeline(toy_scene, run.root, changed, progress=False)
        assert "delete" in str(error.value) and "\n" not in str(error.value)
    assert run.load_config() == recorded

    # no stage was made with the decoding section: a new temperature applies and is recorded
    changed = tiny_config()
    changed.decoding.temperature = 0.5
    assert run_pipeline(toy_scene, run.root, changed, progress=False) == {}
    assert run.load_config().decoding.temperature == 0.5

    # once the semantic stage is incomplete, the new semantic section applies
    (run.root / "semantic" / "point_cloud.ply").unlink()
    changed.semantic.iterations = 7
    assert list(run_pipeline(toy_scene, run.root, changed, progress=False)) == ["semantic"]
    assert json.loads((run.root / "semantic" / "metrics.json").read_text())["iterations"] == 7
    assert run.load_config().semantic.iterations == 7


def labels_of_another_scene(folder: Path) -> Path:
    """LERF-OVS labels of a frame the toy scene does not have."""
    write_labels(folder)
    label = json.loads((folder / "frame_00001.json").read_text())
    label["info"]["name"] = "frame_00099.jpg"
    for path in folder.glob("*.json"):
        path.unlink()
    (folder / "frame_00099.json").write_text(json.dumps(label))
    return folder


def test_bad_input_fails_before_any_stage(complete, toy_scene, tmp_path):
    out = tmp_path / "run"
    cfg = tiny_config()
    labels = toy_scene / "label"

    def scored_on(folder: Path, protocol: str = "lerf-ovs") -> PipelineConfig:
        return dataclasses.replace(cfg, evaluation=EvaluationConfig(labels=folder, protocol=protocol))

    cases = [
        ((tmp_path / "nowhere", out, cfg), {}, "scene folder not found"),
        ((toy_scene, out, scored_on(tmp_path / "no_labels")), {}, "labels folder not found"),
        ((toy_scene, out, scored_on(labels, "nope")), {}, "unknown protocol"),
        ((toy_scene, out, cfg), {"queries": ("red mug", "  ")}, "empty query"),
        ((toy_scene, out, dataclasses.replace(cfg, runtime=RuntimeConfig(device="tpu"))), {}, "not a device"),
        ((toy_scene, out, dataclasses.replace(cfg, runtime=RuntimeConfig(device="cpu", backend="gsplat"))), {},
         "gsplat renders on CUDA only"),
        ((toy_scene, out, dataclasses.replace(cfg, priors=dataclasses.replace(cfg.priors, masks="sam2:/nowhere/sam2.pt"))),
         {}, "/nowhere/sam2.pt"),
        ((toy_scene, out, dataclasses.replace(cfg, priors=dataclasses.replace(cfg.priors, describer="file:/nowhere.json"))),
         {}, "/nowhere.json"),
        ((write_scene(tmp_path / "bare"), out, cfg), {}, "no tracked masks in the capture"),
        ((toy_scene, out, scored_on(labels_of_another_scene(tmp_path / "other_labels"))), {},
         "labels frame index 99 but the scene has 10 cameras"),
    ]
    for args, kwargs, message in cases:
        with pytest.raises(SadgsError, match=message):
            run_pipeline(*args, progress=False, **kwargs)
        assert not (out / "config.json").exists() and not (out / "manifest.json").exists(), message
    with pytest.raises(SadgsError, match="GiB free on its disk"):
        check_free_disk(RunFolder(out), 1 << 60)
    with pytest.raises(SadgsError, match="this run was made from"):
        run_pipeline(write_scene(tmp_path / "other"), complete[0], cfg, progress=False)


def test_eval_and_query_steps_run_once_per_settings(tmp_path, minilm_encoder, capsys):
    run_dir = make_semantic_run(tmp_path, minilm_encoder)
    labels = write_labels(tmp_path / "labels")
    scene = tmp_path / "scene"
    recorded = RunFolder(run_dir).load_config()  # continuing a run starts from its config, as the CLI does

    def variant(frames: str = "all", temperature: float | None = None) -> PipelineConfig:
        decoding = dataclasses.replace(recorded.decoding, temperature=temperature or recorded.decoding.temperature)
        return dataclasses.replace(recorded, evaluation=EvaluationConfig(labels=labels, frames=frames), decoding=decoding)

    ran = run_pipeline(scene, run_dir, variant(), queries=("red mug",), progress=False)
    assert list(ran) == ["query", "eval-lerf-ovs"]
    numbers = json.loads((run_dir / "report.json").read_text())
    assert numbers["semantic"]["loc_acc"] == 1.0
    assert json.loads((RunFolder(run_dir).query_dir("red mug") / "query.json").read_text())["temperature"] == 1.0
    assert RunFolder(run_dir).load_config().evaluation.labels == labels.resolve()  # recorded for `sadgs eval RUN`
    assert run_pipeline(scene, run_dir, variant(), queries=("red mug",), progress=False) == {}
    assert list(run_pipeline(scene, run_dir, variant("test"), progress=False)) == ["eval-lerf-ovs"]
    assert json.loads((run_dir / "eval" / "lerf-ovs.json").read_text())["summary"]["frames"] == 1
    ran = run_pipeline(scene, run_dir, variant("test", 0.5), queries=("red mug",), progress=False)
    assert list(ran) == ["query", "eval-lerf-ovs"]  # a new temperature redoes both
    assert json.loads((run_dir / "eval" / "lerf-ovs.json").read_text())["temperature"] == 0.5
    assert list(run_pipeline(scene, run_dir, variant("test", 0.5), queries=("green plant",), progress=False)) == ["query"]
    other_masks = dataclasses.replace(variant("test", 0.5), query=dataclasses.replace(recorded.query, extract_level=0.5))
    assert list(run_pipeline(scene, run_dir, other_masks, queries=("green plant",), progress=False)) == ["query"]
    assert run_pipeline(scene, run_dir, other_masks, queries=("green plant",), progress=False) == {}


def test_a_batch_task_is_complete_exactly_when_the_run_would_skip_every_stage(complete, toy_scene, tmp_path):
    """`tasks.task_complete` walks the stages `run_pipeline` runs: a complete run of a posed capture (which has
    no poses stage) is complete, also up to one of its stages; a stage it never runs, a query not yet made or a
    stage whose output is gone is not."""
    from sadgs.pipeline.tasks import Task, task_complete

    def task(root: Path = complete[0], **given) -> Task:
        return Task(name="t", where="t", root=root, log=tmp_path / "t.log", data=toy_scene, cfg=tiny_config(), **given)

    assert task_complete(task()) and task_complete(task(stop_after="priors"))
    assert not task_complete(task(stop_after="poses"))  # not a stage of a capture with poses: the run refuses it
    assert not task_complete(task(queries=("red mug",)))
    damaged = copy_of(complete[0], tmp_path)
    (damaged.root / "semantic" / "metrics.json").unlink()
    assert not task_complete(task(damaged.root)) and task_complete(task(damaged.root, stop_after="priors"))


def test_run_command_continues_a_run_from_its_recorded_config(complete, toy_scene, tmp_path, capsys):
    from sadgs.cli import main, parse_command
    from sadgs.pipeline.run import RunCommand

    run = copy_of(complete[0], tmp_path)
    command, started = parse_command("run", RunCommand, [str(toy_scene), "--out", str(run.root)])
    assert started is not None and started[0] == run.root
    assert command.preset == "demo" and command.semantic.iterations == command.geometry.iterations == ITERATIONS
    with pytest.raises(SystemExit) as exit_info:
        main(["run", str(toy_scene), "--out", str(run.root)])
    assert exit_info.value.code == 0
    out = capsys.readouterr().out
    assert "[3/3] semantic: complete, skipped" in out and f"report: {run.root / 'report.md'}" in out
    assert "overrides" not in run.manifest()
    with pytest.raises(SystemExit) as exit_info:
        main(["run", str(toy_scene), "--out", str(run.root), "--preset", "paper"])
    assert exit_info.value.code == 2
    assert "made with --preset demo, not paper" in capsys.readouterr().err


def test_demo_and_bench_commands_default_to_the_demo_preset(tmp_path):
    from sadgs.cli import _default_preset, _preset_from_argv, parse_command
    from sadgs.config import paper_preset
    from sadgs.pipeline.bench import BenchCommand
    from sadgs.pipeline.demo import DemoCommand
    from sadgs.pipeline.run import RunCommand

    assert _default_preset(DemoCommand) == _default_preset(BenchCommand) == "demo"
    assert _default_preset(RunCommand) == "paper"
    assert _preset_from_argv(["--out", "x"]) is None and _preset_from_argv(["--preset=paper"]) == "paper"
    demo, started = parse_command("demo", DemoCommand, ["--out", str(tmp_path / "demo")])
    assert started is None and demo.preset == "demo" and demo.runtime.deterministic
    assert demo.geometry == demo_preset().geometry and demo.semantic == demo_preset().semantic
    paper, _ = parse_command("demo", DemoCommand, ["--out", str(tmp_path / "demo"), "--preset", "paper"])
    assert paper.semantic.iterations == paper_preset().semantic.iterations and not paper.runtime.deterministic
    bench, _ = parse_command("bench", BenchCommand, ["synthetic", "--out", str(tmp_path / "bench")])
    assert bench.preset == "demo" and bench.semantic == demo_preset().semantic
