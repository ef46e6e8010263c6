"""The semantic stage end to end on a tiny run (see conftest.py): outputs, loss, GSFL, resume, bad input."""

import dataclasses
import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers.semantic_tiny_run import H, W, make_tiny_run

from sadgs.config import RuntimeConfig, demo_preset
from sadgs.errors import SadgsError
from sadgs.priors.formats import write_track_mask
from sadgs.run_folder import RunFolder
from sadgs.runtime import resolve_runtime
from sadgs.semantic.head import load_head
from sadgs.semantic.stage import run_semantic
from sadgs.semantic.supervision import SadgsWarning

TORCH = resolve_runtime(RuntimeConfig(device="cpu", backend="torch"))
"""The pure-PyTorch reference rasterizer on the CPU, for every stage run of these tests."""


def tiny_config(iterations=60, **gsfl):
    cfg = demo_preset().semantic
    return dataclasses.replace(
        cfg,
        iterations=iterations,
        checkpoint_every=25,
        gsfl=dataclasses.replace(cfg.gsfl, **{"anchor_every": 10, **gsfl}),
    )


def test_stage_trains_and_writes_every_output(tiny_run):
    metrics = run_semantic(tiny_run, tiny_config(), TORCH, progress=False)
    out = tiny_run / "semantic"
    for name in ("point_cloud.ply", "head.safetensors", "head.json", "loss.csv", "loss.png", "gsfl.csv", "gsfl.png",
                 "metrics.json", "gsfl_truth.json", "gsfl_truth.csv", "checkpoint.pt"):
        assert (out / name).is_file(), name
    assert RunFolder(tiny_run).is_complete("semantic")
    assert metrics["backend"] == "torch" and metrics["device"] == "cpu"
    assert metrics["loss_last_tenth"] < 0.7 * metrics["loss_first_tenth"]
    head, encoder = load_head(out)
    assert encoder == "minilm" and head.out_dim == 384
    from sadgs.gaussians.ply import load_ply

    g = load_ply(out / "point_cloud.ply")
    assert g.features is not None and g.features.shape[1] == 16
    rows = (out / "gsfl.csv").read_text().splitlines()
    assert rows[0] == "step,view,active,tau_conf,mean_consistency,update_rate,fixed,broken"
    assert len(rows) == 61
    warmup = metrics["gsfl_warmup"]
    assert rows[warmup].split(",")[2] == "0" and rows[warmup + 1].split(",")[2] == "1"
    truth = json.loads((out / "gsfl_truth.json").read_text())
    total = truth["total"]
    assert total["wrong"] > 0 and total["right"] > 0
    assert 0 <= total["fixed"] <= total["wrong"] and 0 <= total["broken"] <= total["right"]
    assert set(truth["frames"]) == {"frame_01.png", "frame_02.png", "frame_03.png"}


def test_gsfl_fixes_an_identity_error_that_the_other_views_contradict(tmp_path, minilm):
    camera_x = tuple(np.linspace(-0.2, 0.2, 8))
    run = make_tiny_run(tmp_path, minilm, camera_x=camera_x, wrong_views={3})
    metrics = run_semantic(run, tiny_config(120), TORCH, progress=False)
    truth = json.loads((run / "semantic" / "gsfl_truth.json").read_text())
    wrong_frame = truth["frames"]["frame_03.png"]
    assert wrong_frame["wrong"] > 0 and wrong_frame["fixed"] > 0.75 * wrong_frame["wrong"]
    assert truth["total"]["broken"] == 0
    assert metrics["gsfl_mean_update_rate"] > 0


def test_interrupt_and_resume_continue_exactly(tiny_run, tmp_path, minilm):
    reference_run = make_tiny_run(tmp_path / "reference", minilm)
    run_semantic(reference_run, tiny_config(40), TORCH, progress=False)

    def stop_at_17(step):
        if step == 17:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_semantic(tiny_run, tiny_config(40), TORCH, on_step=stop_at_17, progress=False)
    assert RunFolder(tiny_run).stage_status("semantic") == "interrupted"
    with pytest.raises(SadgsError, match="pass --resume"):
        run_semantic(tiny_run, tiny_config(40), TORCH, progress=False)
    run_semantic(tiny_run, tiny_config(40), TORCH, resume=True, progress=False)
    for name in ("loss.csv", "gsfl.csv", "gsfl_truth.csv"):  # step 17 of 40 is inside the τ_conf ramp (10..30)
        assert (tiny_run / "semantic" / name).read_text() == (reference_run / "semantic" / name).read_text(), name
    from sadgs.gaussians.ply import load_ply

    a = load_ply(tiny_run / "semantic" / "point_cloud.ply").features
    b = load_ply(reference_run / "semantic" / "point_cloud.ply").features
    torch.testing.assert_close(a, b)


SADGS = str(Path(sys.executable).parent / "sadgs")
TINY_FLAGS = ("--runtime.device", "cpu", "--runtime.backend", "torch", "--semantic.iterations", "40",
              "--semantic.checkpoint-every", "25", "--semantic.gsfl.anchor-every", "10")
"""`tiny_config(40)` as a user types it."""


@pytest.mark.slow
def test_ctrl_c_inside_an_iteration_then_resume_gives_the_uninterrupted_outputs(tiny_run, tmp_path, minilm):
    """A real SIGINT lands while iteration 19 renders (its view already taken from the order, GSFL, the EMA and
    Adam still to run). The run finishes that iteration, checkpoints after it and exits 130; `sadgs semantic
    --resume` then ends with exactly the outputs and final state of an uninterrupted run: features, φ, GSFL
    rows and anchors, the EMA sums, the loss rows and the view order."""
    from sadgs.gaussians.ply import load_ply

    reference = make_tiny_run(tmp_path / "reference", minilm)
    straight = subprocess.run([SADGS, "semantic", str(reference), *TINY_FLAGS], capture_output=True, text=True, timeout=600)
    assert straight.returncode == 0, straight.stderr[-2000:]

    driver = Path(__file__).parents[1] / "helpers" / "interrupt_in_render.py"
    pressed = subprocess.run([sys.executable, str(driver), "semantic", "19", "semantic", str(tiny_run), *TINY_FLAGS],
                             capture_output=True, text=True, timeout=600)
    assert pressed.returncode == 130, pressed.stderr[-2000:]
    said = pressed.stdout + pressed.stderr
    assert "finishing this iteration" in said and "checkpoint at iteration 20 written" in said, said[-2000:]
    assert RunFolder(tiny_run).stage_status("semantic") == "interrupted"
    halfway = torch.load(tiny_run / "semantic" / "checkpoint.pt", weights_only=True)
    assert halfway["step"] == 20 and len(halfway["loss_rows"]) == 20 and len(halfway["gsfl"]["rows"]) == 20

    resumed = subprocess.run([SADGS, "semantic", str(tiny_run), "--resume", *TINY_FLAGS], capture_output=True, text=True,
                             timeout=600)
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    a, b = tiny_run / "semantic", reference / "semantic"
    for name in ("loss.csv", "gsfl.csv", "gsfl_truth.csv", "head.safetensors"):
        assert (a / name).read_bytes() == (b / name).read_bytes(), name
    torch.testing.assert_close(load_ply(a / "point_cloud.ply").features, load_ply(b / "point_cloud.ply").features,
                               rtol=0, atol=0)
    final, expected = (torch.load(d / "checkpoint.pt", weights_only=True) for d in (a, b))
    assert final["step"] == expected["step"] == 40
    assert final["order"] == expected["order"] and final["rng"] == expected["rng"]
    assert final["loss_rows"] == expected["loss_rows"] and final["gsfl"]["rows"] == expected["gsfl"]["rows"]
    for key in ("anchors",):
        torch.testing.assert_close(final["gsfl"][key], expected["gsfl"][key], rtol=0, atol=0)
    for key in ("sums", "counts"):
        torch.testing.assert_close(final["gsfl"]["ema"][key], expected["gsfl"]["ema"][key], rtol=0, atol=0)
    torch.testing.assert_close(final["features"], expected["features"], rtol=0, atol=0)


def test_gsfl_off_writes_no_gsfl_outputs(tiny_run):
    metrics = run_semantic(tiny_run, tiny_config(20, enabled=False), TORCH, progress=False)
    assert not metrics["gsfl"]
    assert not (tiny_run / "semantic" / "gsfl.csv").exists()


def test_per_view_baseline_trains_without_gsfl(tiny_run):
    cfg = dataclasses.replace(tiny_config(30), targets="per-view")
    metrics = run_semantic(tiny_run, cfg, TORCH, progress=False)
    assert metrics["targets"] == "per-view" and not metrics["gsfl"]
    assert metrics["loss_last_tenth"] < metrics["loss_first_tenth"]


def test_mask_id_without_anchor_is_background_and_anchor_without_pixels_is_ignored(tmp_path, minilm):
    run = make_tiny_run(tmp_path, minilm, extra_mask_id=77, extra_anchor=True)
    with pytest.warns(SadgsWarning) as record:
        metrics = run_semantic(run, tiny_config(5), TORCH, progress=False)
    messages = " ".join(str(w.message) for w in record)
    assert "mask ids [77] have no anchor" in messages and "track ids [9] have no pixel" in messages
    assert metrics["unanchored_mask_ids"] == [77] and metrics["ignored_anchor_ids"] == [9]
    assert metrics["tracks"] == [1, 2]


def test_incomplete_geometry_or_priors_is_a_one_line_error(tiny_run):
    run = RunFolder(tiny_run)
    run.mark("priors", "interrupted")
    with pytest.raises(SadgsError, match="stage 'priors' is not complete"):
        run_semantic(tiny_run, tiny_config(5), TORCH, progress=False)
    run.mark("geometry", "failed")
    with pytest.raises(SadgsError, match="stage 'geometry' is not complete"):
        run_semantic(tiny_run, tiny_config(5), TORCH, progress=False)
    assert run.stage_status("semantic") is None


def test_mask_of_the_wrong_size_fails_from_the_cli_with_one_line(tiny_run):
    write_track_mask(tiny_run / "priors" / "masks" / "frame_02.png", np.ones((H // 2, W), np.int64))
    result = subprocess.run(
        [sys.executable, "-m", "sadgs", "semantic", str(tiny_run), "--semantic.iterations", "3"],
        capture_output=True,
        text=True,
    )
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "frame_02.png: mask is 32×12 but camera frame_02.png is 32×24" in lines[0]
    assert RunFolder(tiny_run).stage_status("semantic") is None


def test_resume_without_checkpoint_is_an_error(tiny_run):
    with pytest.raises(SadgsError, match="no checkpoint to resume from"):
        run_semantic(tiny_run, tiny_config(5), TORCH, resume=True, progress=False)


def test_corrupt_checkpoint_is_a_one_line_error(tiny_run):
    (tiny_run / "semantic").mkdir()
    (tiny_run / "semantic" / "checkpoint.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(SadgsError, match="checkpoint.pt: corrupt checkpoint"):
        run_semantic(tiny_run, tiny_config(5), TORCH, resume=True, progress=False)


def test_background_term_makes_the_background_irrelevant_to_queries(tiny_run, minilm):
    """With the background term (pulled to "background"), the tracker's background loses to an object query."""
    import torch.nn.functional as F

    from sadgs.config import DecodingConfig
    from sadgs.query.field import SemanticField
    from sadgs.query.relevancy import relevancy

    run_semantic(tiny_run, tiny_config(60), TORCH, progress=False)
    field = SemanticField.open(tiny_run, RunFolder(tiny_run).load_config(), TORCH)
    camera = next(c for c in field.cameras if c.name == "frame_01.png")
    with torch.no_grad():
        projected = F.normalize(field.head(field.render_features(camera)), dim=-1)
    canonical = torch.from_numpy(minilm.encode(list(DecodingConfig().canonical_phrases)))
    rel = relevancy(projected, torch.from_numpy(minilm.encode(["red mug"]))[0], canonical, 0.1)
    from sadgs.priors.formats import read_track_mask

    mask = torch.from_numpy(read_track_mask(tiny_run / "priors" / "masks" / "frame_01.png"))
    # The ideal background feature ("background") scores 0.18 for "red mug" at T = 0.1; in this 32×24 view the
    # pixels next to an object blend the two features, so a few percent of the background sit higher.
    assert float(rel[mask == 0].median()) < 0.25
    assert float((rel[mask == 0] > 0.5).float().mean()) < 0.1
    assert float((rel[mask == 1] > 0.5).float().mean()) > 0.9


def test_background_term_without_phrases_is_a_one_line_error(tiny_run):
    cfg = dataclasses.replace(tiny_config(5), background_phrases=("  ",))
    with pytest.raises(SadgsError, match="semantic.background_phrases is empty"):
        run_semantic(tiny_run, cfg, TORCH, progress=False)
    assert RunFolder(tiny_run).stage_status("semantic") is None


def test_without_a_runtime_the_stage_follows_the_runs_recorded_one(tiny_run):
    run = RunFolder(tiny_run)
    recorded = run.load_config()
    run.save_config(dataclasses.replace(recorded, runtime=RuntimeConfig(device="cpu", backend="torch")))
    metrics = run_semantic(tiny_run, tiny_config(3), progress=False)
    assert metrics["backend"] == "torch" and metrics["device"] == "cpu"
    assert run.load_config().runtime.backend == "torch"


def test_negative_depth_lambda_is_a_one_line_error(tiny_run):
    with pytest.raises(SadgsError, match="--semantic.gsfl.relative-depth-lambda must be >= 0"):
        run_semantic(tiny_run, tiny_config(5, depth_term="relative", relative_depth_lambda=-0.5), TORCH, progress=False)
    assert RunFolder(tiny_run).stage_status("semantic") is None


def test_relative_depth_term_trains_and_is_recorded(tiny_run):
    metrics = run_semantic(tiny_run, tiny_config(20, depth_term="relative"), TORCH, progress=False)
    assert metrics["gsfl_depth_term"] == "relative"
    assert RunFolder(tiny_run).load_config().semantic.gsfl.depth_term == "relative"


@pytest.mark.parametrize(("gsfl", "message"), [
    ({"anchor_every": 0}, "--semantic.gsfl.anchor-every must be at least 1 iteration, got 0"),
    ({"anchor_every": None, "anchor_every_fraction": 0.0}, "--semantic.gsfl.anchor-every-fraction must be in (0, 1], got 0.0"),
])
def test_an_anchor_period_that_makes_no_sense_is_a_one_line_error(tiny_run, gsfl, message):
    with pytest.raises(SadgsError, match=re.escape(message)):
        run_semantic(tiny_run, tiny_config(5, **gsfl), TORCH, progress=False)
    assert not (tiny_run / "semantic" / "checkpoint.pt").exists()
