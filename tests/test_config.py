"""The presets: `paper` is the paper's models and numbers, line by line; `offline` and `demo` depart where documented."""

import dataclasses
from pathlib import Path

import pytest

from sadgs.config import PipelineConfig, demo_preset, offline_preset, paper_preset, to_dict
from sadgs.typed import build

REPO_ROOT = Path(__file__).resolve().parents[1]


PAPER = next((parent / "shared" / "paper" / "sad-gs.tex" for parent in REPO_ROOT.parents
              if (parent / "shared" / "paper" / "sad-gs.tex").is_file()), REPO_ROOT.parent / "shared" / "paper" / "sad-gs.tex")
"""The paper beside the checkout (../shared from a clone), when it is there."""

PAPER_VALUES = [
    # (config path, the paper preset's value, line of sad-gs.tex, what that line says)
    ("geometry.iterations", 30_000, 233, "RGB supervision for 30,000 iterations"),
    ("geometry.sh_degree", 3, 233, "built on standard 3DGS"),
    ("semantic.iterations", 20_000, 233, "for another 20,000 iterations"),
    ("semantic.feature_dim", 16, 114, "d{=}16"),
    ("semantic.hidden_dim", 128, 114, "16 \\to 128 \\to 512"),
    ("semantic.targets", "anchor", 117, "aligned with the anchor"),
    ("semantic.background_weight", 0.0, 127, "set of foreground pixels"),
    ("text_encoder.name", "openclip:ViT-B-16/laion2b_s34b_b88k", 114, "into the CLIP space shared by the anchors"),
    ("priors.masks", "sam:sam_vit_h_4b8939.pth", 233, "ViT-H SAM"),
    ("priors.describer", "qwen3-vl:Qwen3-VL-8B-Instruct", 233, "Qwen3-VL~\\cite{Qwen3-VL} for object-centric descriptions"),
    ("semantic.gsfl.enabled", True, 139, "Geo-Semantic Feedback Loop (GSFL)"),
    ("semantic.gsfl.depth_term", "absolute", 152, "\\exp\\!\\left(-\\lambda \\,|\\nabla D|_{u,v}\\right)"),
    ("semantic.gsfl.depth_lambda", 0.1, 155, "\\lambda{=}0.1"),
    ("semantic.gsfl.warmup_fraction", 5000 / 20000, 158, "T_{\\text{warmup}}=5{,}000"),
    ("semantic.gsfl.ramp_fraction", 10000 / 20000, 158, "over 10{,}000 iterations"),
    ("semantic.gsfl.tau_conf_start", 0.50, 158, "\\tau_0=0.50"),
    ("semantic.gsfl.tau_conf_end", 0.65, 158, "\\tau_1=0.65"),
    ("semantic.gsfl.tau_acc", 0.60, 167, "\\tau_{\\text{acc}}{=}0.60"),
    ("semantic.gsfl.margin", 0.05, 167, "\\delta{=}0.05"),
    ("semantic.gsfl.gate1", True, 181, "Gate~1"),
    ("semantic.gsfl.gate2", True, 184, "Gate~2"),
    ("semantic.gsfl.gate3", True, 164, "Gate 3: margin"),
    ("semantic.gsfl.anchor_ema", True, 196, "using an EMA driven by the tracked masks"),
    ("semantic.gsfl.anchor_every_fraction", 500 / 20000, 196, "\\Delta_{\\text{anc}}=500"),
    ("semantic.gsfl.anchor_every", None, 196, "every $\\Delta_{\\text{anc}}=500$ iterations"),
    ("semantic.gsfl.anchor_momentum", 0.999, 202, "$m=0.999$"),
    ("decoding.canonical_phrases", ("object", "things", "stuff", "texture"), 213, "\\textit{object, things, stuff, texture}"),
    ("decoding.relevancy", "canonical", 213, "four canonical background embeddings"),
]
"""Every value of `paper_preset()` that the paper states, with the line that states it."""

PAPER_GAPS = [
    # (config path, the paper preset's value, line of sad-gs.tex that uses the quantity without a value)
    ("anchors.tau", 0.70, 109, "\\tau"),
    ("decoding.temperature", 0.1, 213, "scaled by a decoding temperature $T$"),
]
"""Values the paper uses without fixing them (its gate ablation lists a T per variant on one scene): sadgs's
choice, each a row of docs/paper-deviations.md."""


def value_at(cfg, path: str):
    for name in path.split("."):
        cfg = getattr(cfg, name)
    return cfg


@pytest.mark.parametrize(("path", "value", "line", "quote"), PAPER_VALUES, ids=[row[0] for row in PAPER_VALUES])
def test_paper_preset_has_the_papers_value(path, value, line, quote):
    assert value_at(paper_preset(), path) == value


@pytest.mark.parametrize(("path", "value", "line", "quote"), PAPER_VALUES + PAPER_GAPS,
                         ids=[row[0] for row in PAPER_VALUES + PAPER_GAPS])
def test_the_cited_paper_line_says_it(path, value, line, quote):
    if not PAPER.is_file():
        pytest.skip("../shared/paper is absent")
    assert quote in PAPER.read_text().splitlines()[line - 1]


@pytest.mark.parametrize(("path", "value", "line", "quote"), PAPER_GAPS, ids=[row[0] for row in PAPER_GAPS])
def test_the_papers_gaps_are_filled_and_written_down(path, value, line, quote):
    assert value_at(paper_preset(), path) == value
    assert f"`--{path.replace('_', '-')}" in (REPO_ROOT / "docs" / "paper-deviations.md").read_text()


def test_the_paper_schedule_makes_30_ema_updates_at_any_length():
    from sadgs.semantic.gsfl import GSFLSchedule

    gsfl = paper_preset().semantic.gsfl
    for iterations, period in ((20_000, 500), (2_000, 50), (600, 15)):
        schedule = GSFLSchedule.from_config(gsfl, iterations)
        assert (schedule.anchor_every, schedule.anchor_updates) == (period, 30)
    absolute = GSFLSchedule.from_config(dataclasses.replace(gsfl, anchor_every=500), 2_000)
    assert (absolute.anchor_every, absolute.anchor_updates) == (500, 3)


def test_offline_preset_is_the_paper_schedule_in_the_minilm_space():
    offline, paper, demo = offline_preset(), paper_preset(), demo_preset()
    assert offline.preset == "offline" and offline.text_encoder.name == "minilm"
    assert (offline.geometry, offline.semantic) == (paper.geometry, paper.semantic)
    assert offline.decoding.temperature == demo.decoding.temperature == 1.0
    assert offline.query.relevancy_threshold == demo.query.relevancy_threshold == 0.6
    assert offline.priors.masks == "auto" and offline.priors.describer == "auto"


def test_demo_preset_departures_are_the_documented_ones():
    demo, paper = demo_preset(), paper_preset()
    assert demo.text_encoder.name == "minilm" and demo.priors == offline_preset().priors
    assert demo.semantic.background_weight == 1.0 and demo.semantic.background_phrases == ("background",)
    assert demo.decoding.temperature == 1.0 and demo.query.relevancy_threshold == 0.6
    assert demo.preset == "demo" and demo.runtime.deterministic is True
    assert demo.semantic.gsfl.depth_term == "relative" and demo.semantic.gsfl.anchor_every is None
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
    from sadgs.run_folder import RUN_FORMAT, RunFolder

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
