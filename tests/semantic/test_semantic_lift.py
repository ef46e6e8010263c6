"""`--semantic.method lift`: the votes, their storage, GSFL as rounds, resuming, and the field read by queries."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers.semantic_tiny_run import OBJECTS, make_tiny_run

from sadgs.config import PipelineConfig, RuntimeConfig, demo_preset
from sadgs.errors import SadgsError
from sadgs.run_folder import RunFolder
from sadgs.runtime import resolve_runtime
from sadgs.semantic.data import SemanticData
from sadgs.semantic.lift import LiftState, dense, lift_vectors, read_lift, round_tau, strongest
from sadgs.semantic.stage import run_semantic

TORCH = resolve_runtime(RuntimeConfig(device="cpu", backend="torch"))
CPU = resolve_runtime(RuntimeConfig(device="cpu", backend="cpu"))
SADGS = str(Path(sys.executable).parent / "sadgs")


def lift_config(rounds: int = 3, **changes):
    cfg = demo_preset().semantic
    return dataclasses.replace(cfg, method="lift", gsfl=dataclasses.replace(cfg.gsfl, rounds=rounds), **changes)


def state_of(run: Path, runtime=TORCH) -> LiftState:
    cfg = dataclasses.replace(RunFolder(run).load_config(), semantic=lift_config())
    data = SemanticData(RunFolder(run), cfg, runtime)
    return LiftState(data, cfg.semantic, lift_vectors(data))


def test_votes_are_each_gaussians_blending_weight_inside_each_label(tiny_run):
    """Per view, Σ_k v_ik is the Gaussian's total blending weight over the labelled pixels (one probe channel),
    and the native kernel's votes equal the pure-PyTorch reference's."""
    state = state_of(tiny_run)
    view = state.data.views[0]
    labels = state.view_labels(view, view.labels)
    state.vote(view, labels)
    votes = state.votes.clone()
    probe = torch.ones(len(state.data.gaussians), 1, requires_grad=True)
    rendered, _ = state.data.render(view, probe)
    rendered[labels >= 0, 0].sum().backward()
    np.testing.assert_allclose(votes.sum(dim=1).numpy(), probe.grad[:, 0].double().numpy(), rtol=1e-5, atol=1e-6)
    native = state_of(tiny_run, CPU)
    native.vote(native.data.views[0], labels)
    np.testing.assert_allclose(native.votes.numpy(), votes.numpy(), rtol=1e-4, atol=1e-6)
    assert votes.shape == (len(state.data.gaussians), 3) and float(votes.min()) >= 0


def test_strongest_keeps_k_objects_renormalised_and_unseen_gaussians_are_background():
    votes = torch.tensor([[3.0, 1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0], [1.0, 2.0, 3.0, 4.0]], dtype=torch.float64)
    objects, weights = strongest(votes, 2)
    assert objects.tolist() == [[0, 1], [3, -1], [3, 2]]
    np.testing.assert_allclose(weights.numpy(), [[0.75, 0.25], [1.0, 0.0], [4 / 7, 3 / 7]], rtol=1e-6)
    pi = dense(objects, weights, 4)
    np.testing.assert_allclose(pi.sum(dim=1).numpy(), 1.0, rtol=1e-6)
    assert pi[1].tolist() == [0.0, 0.0, 0.0, 1.0]


def test_tau_ramps_over_the_rounds():
    cfg = lift_config(rounds=3)
    assert [round(round_tau(cfg, r), 4) for r in (1, 2, 3)] == [0.5, 0.575, 0.65]
    assert round_tau(lift_config(rounds=1), 1) == 0.65


def test_lift_writes_its_field_and_each_object_holds_its_gaussians(tiny_run):
    metrics = run_semantic(tiny_run, lift_config(), TORCH, progress=False)
    out = tiny_run / "semantic"
    for name in ("lift.safetensors", "lift.json", "head.json", "head.safetensors", "gsfl_rounds.csv", "gsfl.png",
                 "gsfl_truth.json", "metrics.json"):
        assert (out / name).is_file(), name
    assert RunFolder(tiny_run).is_complete("semantic")
    assert metrics["method"] == "lift" and metrics["rounds"] == 3 and metrics["mask_agreement"] > 0.9
    assert json.loads((out / "head.json").read_text())["kind"] == "anchor-mixture"
    from sadgs.gaussians.ply import load_ply

    gaussians = load_ply(tiny_run / "geometry" / "point_cloud.ply")
    pi = read_lift(out, len(gaussians), 3)
    x = gaussians.means[:, 0]
    left = (x > OBJECTS[1][0]) & (x < OBJECTS[1][1])
    seen = pi[:, 2] < 1  # Gaussians some view sees
    assert float(pi[left & seen, 0].mean()) > 0.8  # object 1's Gaussians vote for anchor row 0 (track 1)
    rows = (out / "gsfl_rounds.csv").read_text().splitlines()
    assert rows[0] == "round,view,tau_conf,mean_consistency,update_rate,fixed,broken" and len(rows) == 1 + 3 * 3


def test_gsfl_rounds_relabel_an_identity_error_that_the_other_views_contradict(tmp_path, minilm):
    """Six of seven views say the strip is object 2, so its Gaussians vote ~6/7 for object 2. With MiniLM's anchors
    0.28 apart, such a pixel still scores C = (1 + 0.42) / 2 ≈ 0.71 for the wrong label, above the paper's τ_conf
    (0.50 → 0.65): Gate 1 stops every wrong pixel. Without Gate 1, Gates 2 and 3 relabel them all and nothing else."""
    run = make_tiny_run(tmp_path, minilm, camera_x=tuple(np.linspace(-0.2, 0.2, 8)), wrong_views={3})
    run_semantic(run, lift_config(), TORCH, progress=False)
    paper = json.loads((run / "semantic" / "gsfl_truth.json").read_text())["frames"]["frame_03.png"]
    assert paper["wrong"] > 0 and paper["wrong_not_candidate"] == paper["wrong"] and paper["fixed"] == 0
    free = lift_config()
    free = dataclasses.replace(free, gsfl=dataclasses.replace(free.gsfl, gate1=False))
    again = make_tiny_run(tmp_path / "no_gate1", minilm, camera_x=tuple(np.linspace(-0.2, 0.2, 8)), wrong_views={3})
    run_semantic(again, free, TORCH, progress=False)
    truth = json.loads((again / "semantic" / "gsfl_truth.json").read_text())
    wrong = truth["frames"]["frame_03.png"]
    assert wrong["wrong"] > 0 and wrong["fixed"] > 0.75 * wrong["wrong"]
    assert truth["total"]["broken"] == 0


def test_interrupted_lift_resumes_to_the_same_field(tiny_run, tmp_path, minilm):
    reference = make_tiny_run(tmp_path / "reference", minilm)
    run_semantic(reference, lift_config(), TORCH, progress=False)

    def stop_at_5(step):
        if step == 5:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_semantic(tiny_run, lift_config(), TORCH, on_step=stop_at_5, progress=False)
    assert RunFolder(tiny_run).stage_status("semantic") == "interrupted"
    run_semantic(tiny_run, lift_config(), TORCH, resume=True, progress=False)
    for name in ("lift.safetensors", "gsfl_rounds.csv", "gsfl_truth.csv"):
        assert (tiny_run / "semantic" / name).read_bytes() == (reference / "semantic" / name).read_bytes(), name


@pytest.mark.parametrize(("flags", "message"), [
    (("--semantic.gsfl.rounds", "-1"), "--semantic.gsfl.rounds -1 must be >= 0"),
    (("--semantic.lift-objects", "0"), "--semantic.lift-objects 0 >= 1"),
    (("--semantic.background-phrases",), "background_phrases is empty"),
])
def test_bad_lift_settings_are_one_line_errors(tiny_run, flags, message):
    result = subprocess.run([SADGS, "semantic", str(tiny_run), "--semantic.method", "lift", "--runtime.device", "cpu", *flags],
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 2 and message in result.stderr, result.stderr[-2000:]
    assert len([line for line in result.stderr.splitlines() if line.startswith("sadgs: error:")]) == 1
    assert not RunFolder(tiny_run).is_complete("semantic")


def test_a_damaged_lift_file_is_a_one_line_error(tiny_run):
    from sadgs.query.field import SemanticField

    run_semantic(tiny_run, lift_config(rounds=0), TORCH, progress=False)
    (tiny_run / "semantic" / "lift.safetensors").write_bytes(b"not safetensors")
    with pytest.raises(SadgsError, match="unreadable lifted field"):
        SemanticField.open(tiny_run, RunFolder(tiny_run).load_config(), TORCH)


def test_queries_exports_and_the_viewer_read_the_lifted_field(tmp_path, minilm):
    """The installed commands, as a user types them, on a lifted run whose tracker makes no error: the query
    finds the red mug's cluster and the export holds its Gaussians."""
    tiny_run = make_tiny_run(tmp_path / "clean", minilm, wrong_views=set())
    lifted = subprocess.run([SADGS, "semantic", str(tiny_run), "--semantic.method", "lift", "--runtime.device", "cpu"],
                            capture_output=True, text=True, timeout=300)
    assert lifted.returncode == 0, lifted.stderr[-2000:]
    assert "agree with the masks" in lifted.stdout
    query = subprocess.run([SADGS, "query", str(tiny_run), "--queries", "red mug", "--runtime.device", "cpu"],
                           capture_output=True, text=True, timeout=300)
    assert query.returncode == 0, query.stderr[-2000:]
    summary = json.loads((tiny_run / "query" / "red_mug" / "query.json").read_text())
    x = summary["gaussian"]["position"][0]
    assert OBJECTS[1][0] < x < OBJECTS[1][1]  # the most relevant Gaussian is on the red mug
    ply = tmp_path / "mug.ply"
    export = subprocess.run([SADGS, "export", str(tiny_run), "--queries", "red mug", "--out", str(ply),
                             "--runtime.device", "cpu", "--query.extract-min-weight", "0.1"],
                            capture_output=True, text=True, timeout=300)
    assert export.returncode == 0, export.stderr[-2000:]
    from sadgs.gaussians.ply import load_ply

    means = load_ply(ply).means
    assert len(means) > 0 and bool(((means[:, 0] > OBJECTS[1][0]) & (means[:, 0] < OBJECTS[1][1])).float().mean() > 0.9)
    from sadgs.viewer.session import ViewerSession

    session = ViewerSession.open(tiny_run, RunFolder(tiny_run).load_config(), TORCH)
    result = session.query("red mug")
    assert OBJECTS[1][0] < result.best_position[0] < OBJECTS[1][1]


def test_config_records_the_method():
    cfg = PipelineConfig()
    assert cfg.semantic.method == "distill" and cfg.semantic.gsfl.rounds == 3 and cfg.semantic.lift_objects == 8
