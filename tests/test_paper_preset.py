"""`--preset paper` as a user runs it: the installed `sadgs run` in a subprocess, on a toy `sadgs synth` capture.

Without the paper's model files the run stops in preflight, before geometry, with one line naming the file
to get and the flag that takes another. With them it runs end to end in the paper's 512-d CLIP space: the
text tower is a randomly initialised OpenCLIP ViT-B/16 built from open_clip's own config, written by the test
into a Hugging Face cache laid out as the hub lays out `laion2b_s34b_b88k`, where sadgs looks for that tag.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from sadgs.config import PAPER_TEXT_ENCODER

pytest.importorskip("open_clip")

SADGS = Path(sys.executable).with_name("sadgs")
CLIP_REPO = "models--laion--CLIP-ViT-B-16-laion2B-s34B-b88K"
"""Where the hub cache keeps open_clip's ViT-B-16/laion2b_s34b_b88k."""


@pytest.fixture(scope="module")
def clip_hub_cache(tmp_path_factory) -> Path:
    """A hub cache holding a random ViT-B/16 under the name of the paper's CLIP weights."""
    import open_clip
    import torch
    from safetensors.torch import save_file

    torch.manual_seed(0)
    model = open_clip.create_model("ViT-B-16", pretrained=None)
    cache = tmp_path_factory.mktemp("hub")
    snapshot = cache / CLIP_REPO / "snapshots" / ("0" * 40)
    snapshot.mkdir(parents=True)
    (cache / CLIP_REPO / "refs").mkdir()
    (cache / CLIP_REPO / "refs" / "main").write_text("0" * 40)
    save_file({k: v.half().contiguous() for k, v in model.state_dict().items()}, str(snapshot / "open_clip_model.safetensors"))
    return cache


def sadgs(*args: object, env: dict[str, str]) -> subprocess.CompletedProcess:
    return subprocess.run([str(SADGS), *map(str, args)], capture_output=True, text=True, timeout=900,
                          env={**os.environ, **env})


def local_only(tmp_path: Path, hub: Path | None = None) -> dict[str, str]:
    """An empty weights folder and a hub cache that holds nothing (or `hub`): no model file is found elsewhere."""
    (tmp_path / "weights").mkdir(exist_ok=True)
    return {"SADGS_WEIGHTS": str(tmp_path / "weights"), "HF_HUB_CACHE": str(hub or tmp_path / "empty_hub"),
            "HF_HOME": str(tmp_path / "hf_home")}


def the_error(result: subprocess.CompletedProcess) -> str:
    assert result.returncode == 2, (result.returncode, result.stdout[-2000:], result.stderr[-3000:])
    errors = [line for line in result.stderr.splitlines() if line.startswith("sadgs: error:")]
    assert len(errors) == 1 and "Traceback" not in result.stderr, result.stderr[-3000:]
    return errors[0]


def test_paper_preset_without_its_models_stops_in_preflight_naming_each_file_and_flag(toy_scene, tmp_path):
    env = local_only(tmp_path)
    run = tmp_path / "run"
    missing = [
        ([], ["sam_vit_h_4b8939.pth", str(tmp_path / "weights"), "--priors.masks sam:<file>"]),
        (["--priors.masks", "import-gg"], ["Qwen3-VL-8B-Instruct", "--priors.describer qwen3-vl:<model dir>"]),
        (["--priors.masks", "import-gg", "--priors.describer", "file"],
         ["laion2b_s34b_b88k", "not in the local cache", "--text-encoder.name openclip:ViT-B-16/<file>"]),
    ]
    for flags, fragments in missing:
        error = the_error(sadgs("run", toy_scene, "--out", run, "--preset", "paper", *flags, env=env))
        for fragment in fragments:
            assert fragment in error, error
        assert not (run / "manifest.json").exists()  # nothing started


def test_sam_weights_in_the_weights_folder_are_found_by_name(toy_scene, tmp_path):
    env = local_only(tmp_path)
    (tmp_path / "weights" / "sam_vit_h_4b8939.pth").write_bytes(b"not a checkpoint")
    error = the_error(sadgs("run", toy_scene, "--out", tmp_path / "run", "--preset", "paper", env=env))
    assert str(tmp_path / "weights" / "sam_vit_h_4b8939.pth") in error and "SAM checkpoint not found" not in error


@pytest.mark.slow
def test_paper_preset_runs_end_to_end_in_the_clip_space(toy_scene, clip_hub_cache, tmp_path):
    run = tmp_path / "run"
    result = sadgs("run", toy_scene, "--out", run, "--preset", "paper", "--priors.masks", "import-gg",
                   "--priors.describer", "file", "--geometry.iterations", "20", "--semantic.iterations", "40",
                   "--runtime.threads", "2", "--queries", "red mug", env=local_only(tmp_path, clip_hub_cache))
    assert result.returncode == 0, result.stderr[-3000:]
    config = json.loads((run / "config.json").read_text())
    assert config["preset"] == "paper" and config["text_encoder"]["name"] == PAPER_TEXT_ENCODER
    anchors = json.loads((run / "priors" / "anchors.json").read_text())
    assert anchors["dim"] == 512 and anchors["encoder"] == PAPER_TEXT_ENCODER
    semantic = json.loads((run / "semantic" / "metrics.json").read_text())
    # the paper's schedule at 40 iterations: warm-up 10, Δ_anc = 1, (40 − 10) / 1 = 30 updates, as at 20k
    assert (semantic["gsfl_warmup"], semantic["gsfl_anchor_every"], semantic["gsfl_anchor_updates"]) == (10, 1, 30)
    assert "30 anchor EMA updates (every 1)" in result.stdout
    assert f"Consensus anchors in `{PAPER_TEXT_ENCODER}`" in (run / "report.md").read_text()
    assert any((run / "query").iterdir())  # the query ran: its maps, masks and figure
    shown = json.loads(sadgs("config", run, env=local_only(tmp_path)).stdout)  # what later commands start from
    assert shown["text_encoder"]["name"] == PAPER_TEXT_ENCODER and shown["priors"]["masks"].startswith("import-gg:")


def test_sadgs_config_prints_the_paper_preset_and_the_flags_given(tmp_path):
    env = local_only(tmp_path)
    shown = sadgs("config", "--preset", "paper", "--semantic.iterations", "2000", env=env)
    assert shown.returncode == 0, shown.stderr
    config = json.loads(shown.stdout)
    assert config["preset"] == "paper" and config["text_encoder"]["name"] == PAPER_TEXT_ENCODER
    assert config["priors"]["masks"] == "sam:sam_vit_h_4b8939.pth" and config["semantic"]["iterations"] == 2000
    assert config["semantic"]["gsfl"]["anchor_every_fraction"] == 0.025 and config["semantic"]["gsfl"]["anchor_every"] is None
    offline = json.loads(sadgs("config", "--preset", "offline", env=env).stdout)
    assert offline["text_encoder"]["name"] == "minilm" and offline["decoding"]["temperature"] == 1.0
    assert "no config.json: not a run folder" in the_error(sadgs("config", tmp_path / "nothing", env=env))
