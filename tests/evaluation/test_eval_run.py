"""`sadgs eval RUN`: scoring a run whose answers are known, label-size scaling, frame selection, the sweep, bad input."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from helpers.pipeline_eval_run import CAMERA_X, make_semantic_run, write_labels

import dataclasses

from sadgs.config import SweepConfig, demo_preset
from sadgs.errors import SadgsError
from sadgs.evaluation.run_eval import camera_at_size, evaluate_run
from sadgs.pipeline.report import write_run_report
from sadgs.run_folder import RunFolder


@pytest.fixture(scope="module")
def semantic_run(tmp_path_factory, minilm_encoder) -> Path:
    root = tmp_path_factory.mktemp("eval_run")
    run = make_semantic_run(root, minilm_encoder)
    write_labels(root / "labels")
    return run


def test_eval_scores_the_known_field_and_writes_json_and_report(semantic_run):
    summary = evaluate_run(semantic_run, "lerf-ovs", semantic_run.parent / "labels", progress=False)
    assert summary["summary"]["frames"] == len(CAMERA_X)
    assert summary["summary"]["pairs"] == 2 * len(CAMERA_X)
    # each query is relevant on its own square only: the squares are segmented and localised
    for name, scores in summary["per_category"].items():
        assert scores["miou"] > 0.6, name
        assert scores["localization_accuracy"] == 1.0, name
    saved = json.loads((semantic_run / "eval" / "lerf-ovs.json").read_text())
    assert saved["summary"]["miou"] == pytest.approx(summary["summary"]["miou"])
    assert not (semantic_run / "report.md").exists()  # the report is the CLI's and the pipeline's to write
    write_run_report(RunFolder(semantic_run))
    report = (semantic_run / "report.md").read_text()
    assert "| lerf-ovs | 4 | 8 |" in report
    numbers = json.loads((semantic_run / "report.json").read_text())
    assert numbers["semantic"]["miou"] == pytest.approx(summary["summary"]["miou"])
    assert numbers["semantic"]["loc_acc"] == 1.0
    assert numbers["semantic"]["relevancy"] == summary["relevancy"] == "canonical"
    per_query = numbers["semantic"]["per_query"]
    assert set(per_query) == {"red mug", "green plant"}
    for name, scores in summary["per_category"].items():
        assert per_query[name] == {"miou": pytest.approx(scores["miou"]), "loc_acc": 1.0, "pairs": len(CAMERA_X)}
    manifest = json.loads((semantic_run / "manifest.json").read_text())
    assert manifest["stages"]["eval-lerf-ovs"]["status"] == "complete"


def test_labels_at_twice_the_camera_size_render_at_label_resolution(semantic_run, tmp_path):
    labels = write_labels(tmp_path / "labels_2x", scale=2.0)
    summary = evaluate_run(semantic_run, "lerf-ovs", labels, progress=False)
    assert summary["frames"][0]["queries"][0]["iou"] > 0.6
    assert summary["summary"]["localization_accuracy"] == 1.0


def test_camera_at_size_scales_intrinsics_per_axis(semantic_run):
    from sadgs.scene.types import Camera

    K = np.array([[30.0, 0, 16], [0, 30.0, 12], [0, 0, 1]])
    camera = Camera("a.png", K, np.eye(4), 32, 24, Path("a.png"))
    scaled = camera_at_size(camera, 48, 96)
    assert (scaled.width, scaled.height) == (96, 48)
    np.testing.assert_allclose(scaled.K, [[90.0, 0, 48], [0, 60.0, 24], [0, 0, 1]])
    assert camera_at_size(camera, 24, 32) is camera


def test_frames_test_keeps_only_held_out_views(semantic_run):
    # test_every = 8 holds out the first of the 4 cameras
    summary = evaluate_run(semantic_run, "lerf-ovs", semantic_run.parent / "labels", frames="test", progress=False)
    assert [f["frame"] for f in summary["frames"]] == ["frame_00001"]
    with pytest.raises(SadgsError, match="none of the 1 labelled frames is a train view"):
        only_test = semantic_run.parent / "labels_test_only"
        only_test.mkdir(exist_ok=True)
        shutil.copy(semantic_run.parent / "labels" / "frame_00001.json", only_test)
        evaluate_run(semantic_run, "lerf-ovs", only_test, frames="train", progress=False)


def test_sweep_grid_shape_figure_and_that_the_mask_threshold_matters(semantic_run):
    sweep = SweepConfig(temperatures=(0.05, 0.1, 1.0), mask_thresholds=(0.2, 0.4, 0.6, 0.99))
    summary = evaluate_run(semantic_run, "lerf-ovs", semantic_run.parent / "labels", sweep=sweep, progress=False)
    grid = json.loads((semantic_run / "eval" / "lerf-ovs_sweep.json").read_text())
    assert np.asarray(grid["miou"]).shape == (3, 4)
    assert len(grid["localization_accuracy"]) == 3
    assert (semantic_run / "eval" / "lerf-ovs_sweep.png").stat().st_size > 1000
    assert grid["mask_thresholds"] == [0.2, 0.4, 0.6, 0.99] and set(grid["best"]) == {"temperature", "mask_threshold", "miou"}
    # at the protocol's own threshold and the run's temperature (the demo preset's T = 1, the grid's last) the
    # sweep reproduces the plain score
    assert summary["temperature"] == 1.0
    assert grid["miou"][2][1] == pytest.approx(summary["summary"]["miou"])
    # a threshold of 0.99 keeps almost nothing of the squares: the grid is not constant
    assert grid["miou"][2][3] < grid["miou"][2][1]
    assert grid["best"]["miou"] == pytest.approx(np.max(grid["miou"]))
    write_run_report(RunFolder(semantic_run))
    assert "lerf-ovs_sweep.png" in (semantic_run / "report.md").read_text()


def test_temperature_comes_from_the_runs_config_unless_one_is_given(semantic_run):
    recorded = RunFolder(semantic_run).load_config()
    assert recorded.decoding.temperature == demo_preset().decoding.temperature == 1.0
    plain = evaluate_run(semantic_run, "lerf-ovs", semantic_run.parent / "labels", progress=False)
    assert plain["temperature"] == 1.0
    assert plain["canonical_phrases"] == list(recorded.decoding.canonical_phrases)
    cfg = dataclasses.replace(recorded, decoding=dataclasses.replace(recorded.decoding, temperature=0.5))
    hot = evaluate_run(semantic_run, "lerf-ovs", semantic_run.parent / "labels", cfg=cfg, progress=False)
    assert hot["temperature"] == 0.5
    assert RunFolder(semantic_run).manifest()["stages"]["eval-lerf-ovs"]["metrics"]["temperature"] == 0.5


def test_bad_inputs_are_one_line_errors(semantic_run, tmp_path, minilm_encoder):
    labels = semantic_run.parent / "labels"
    with pytest.raises(SadgsError, match="unknown protocol 'lerf'"):
        evaluate_run(semantic_run, "lerf", labels, progress=False)
    with pytest.raises(SadgsError, match="labels folder not found"):
        evaluate_run(semantic_run, "lerf-ovs", tmp_path / "nowhere", progress=False)
    with pytest.raises(SadgsError, match="closed-set"):
        evaluate_run(semantic_run, "3d-ovs", labels, sweep=SweepConfig(), progress=False)
    untrained = make_semantic_run(tmp_path / "untrained", minilm_encoder, semantic=False)
    with pytest.raises(SadgsError, match="no semantic stage"):
        evaluate_run(untrained, "lerf-ovs", labels, progress=False)
    assert not (untrained / "eval").exists()
    other_scene = tmp_path / "labels_other"
    other_scene.mkdir()
    label = json.loads((labels / "frame_00001.json").read_text())
    label["info"]["name"] = "frame_00009.jpg"
    (other_scene / "frame_00009.json").write_text(json.dumps(label))
    with pytest.raises(SadgsError, match="labels frame index 9 but the scene has 4 cameras"):
        evaluate_run(semantic_run, "lerf-ovs", other_scene, progress=False)


def test_eval_cli_exit_code_and_message(semantic_run, capsys):
    from sadgs.cli import main

    with pytest.raises(SystemExit) as exit_info:
        main(["eval", str(semantic_run), "--labels", str(semantic_run.parent / "missing")])
    assert exit_info.value.code == 2
    assert "labels folder not found" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_info:
        main(["eval", str(semantic_run), "--labels", str(semantic_run.parent / "labels"), "--frames", "test"])
    assert exit_info.value.code == 0
    assert "| lerf-ovs | 1 | 2 |" in capsys.readouterr().out
    assert "| lerf-ovs | 1 | 2 |" in (semantic_run / "report.md").read_text()  # the CLI rebuilds the run's report


def test_scene_aware_mode_with_derived_calibration_is_recorded_in_the_report(semantic_run):
    """The run's anchors (written here: one per square, with held-in descriptions) turn on the scene-aware mode;
    T and the threshold are derived from them, and eval JSON and report.json say so."""
    from sadgs.priors.anchors import Anchors, save_anchors
    from sadgs.priors.text_encoders import get_text_encoder
    from sadgs.config import TextEncoderConfig

    encoder = get_text_encoder(TextEncoderConfig(name="minilm"))
    kept = {1: ["red mug", "a red mug", "a red coffee cup"], 2: ["green plant", "a green plant", "a potted plant"]}
    save_anchors(Anchors(ids=[1, 2], names=["red mug", "green plant"], vectors=encoder.encode(["red mug", "green plant"]),
                         kept=kept, dropped={1: [], 2: []}, encoder="minilm"), semantic_run / "priors")
    recorded = RunFolder(semantic_run).load_config()
    cfg = dataclasses.replace(recorded, decoding=dataclasses.replace(recorded.decoding, relevancy="scene", temperature=None),
                              query=dataclasses.replace(recorded.query, relevancy_threshold=None))
    summary = evaluate_run(semantic_run, "lerf-ovs", semantic_run.parent / "labels", cfg=cfg, progress=False)
    assert summary["relevancy"] == "scene" and summary["temperature_source"] == "derived"
    calibration = summary["calibration"]
    assert summary["temperature"] == pytest.approx(calibration["temperature"], abs=1e-5) and calibration["temperature"] > 0
    assert calibration["positive_margin"] > calibration["negative_margin"]
    for name, scores in summary["per_category"].items():
        assert scores["localization_accuracy"] == 1.0 and scores["miou"] > 0.6, name
    write_run_report(RunFolder(semantic_run))
    numbers = json.loads((semantic_run / "report.json").read_text())
    assert numbers["semantic"]["relevancy"] == "scene"
    assert "scene relevancy" in (semantic_run / "report.md").read_text()
