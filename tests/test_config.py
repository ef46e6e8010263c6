"""The presets: `paper` is the paper's method and numbers; `demo` only departs where documented."""

from sadgs.config import PipelineConfig, demo_preset, paper_preset, to_dict
from sadgs.typed import build


def test_paper_preset_has_the_papers_schedule_and_loss():
    cfg = paper_preset()
    assert cfg.geometry.iterations == 30_000 and cfg.semantic.iterations == 20_000
    assert cfg.semantic.feature_dim == 16 and cfg.semantic.hidden_dim == 128
    assert cfg.semantic.background_weight == 0.0  # L_sad over the foreground only, exactly as the paper
    g = cfg.semantic.gsfl
    assert (g.depth_lambda, g.tau_conf_start, g.tau_conf_end, g.tau_acc, g.margin) == (0.1, 0.50, 0.65, 0.60, 0.05)
    assert (g.anchor_every, g.anchor_momentum) == (500, 0.999)
    assert g.depth_term == "absolute"  # exp(−0.1 |∇D|), the paper's geometric term
    assert g.warmup_fraction * cfg.semantic.iterations == 5000 and g.ramp_fraction * cfg.semantic.iterations == 10_000
    assert cfg.decoding.temperature == 0.1 and cfg.decoding.canonical_phrases == ("object", "things", "stuff", "texture")
    assert cfg.preset == "paper" and cfg.runtime.deterministic is False


def test_demo_preset_departures_are_the_documented_ones():
    demo, paper = demo_preset(), paper_preset()
    assert demo.semantic.background_weight == 1.0 and demo.semantic.background_phrases == ("background",)
    assert demo.decoding.temperature == 1.0 and demo.query.relevancy_threshold == 0.6
    assert demo.preset == "demo" and demo.runtime.deterministic is True
    assert demo.semantic.gsfl.depth_term == "relative" and demo.semantic.gsfl.anchor_every == 15
    assert demo.geometry.iterations < paper.geometry.iterations and demo.semantic.iterations < paper.semantic.iterations


def test_config_round_trips_through_json_dicts():
    cfg = demo_preset()
    import json

    assert build(PipelineConfig, json.loads(json.dumps(to_dict(cfg)))) == cfg


def test_a_run_folder_records_its_format_and_refuses_another(tmp_path):
    import json

    import pytest

    from sadgs import __version__
    from sadgs.errors import SadgsError
    from sadgs.runs import RUN_FORMAT, RunFolder

    run = RunFolder(tmp_path / "run")
    run.save_config(demo_preset())
    recorded = json.loads(run.config_path.read_text())
    assert recorded["sadgs_version"] == __version__ and recorded["run_format"] == RUN_FORMAT
    assert run.load_config() == demo_preset()
    recorded["run_format"] = RUN_FORMAT - 1
    run.config_path.write_text(json.dumps(recorded))
    with pytest.raises(SadgsError, match="does not read"):
        run.load_config()


def test_differences_name_every_changed_leaf():
    from sadgs.config import differences

    changed = demo_preset()
    changed.decoding.temperature = 0.5
    changed.runtime.backend = "torch"
    assert differences(demo_preset(), changed) == ["decoding.temperature 1.0 → 0.5", "runtime.backend auto → torch"]
