"""Geometry training on a tiny rendered scene: densification with our rasterizer, learning, resume, CLI."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest
import torch

from sadgs.config import DataConfig, DensifyConfig, GeometryConfig, PipelineConfig, RuntimeConfig
from sadgs.geometry.metrics import psnr
from sadgs.geometry.stage import run_geometry
from sadgs.geometry.trainer import GeometryTrainer
from sadgs.run_folder import RunFolder
from sadgs.runtime import resolve_runtime
from sadgs.scene import load_image, load_scene

DATA = DataConfig(test_every=5)
TORCH_CONFIG = RuntimeConfig(device="cpu", backend="torch")
TORCH = resolve_runtime(TORCH_CONFIG)
"""The pure-PyTorch reference rasterizer on the CPU."""


def _cfg(iterations: int, **densify) -> GeometryConfig:
    return GeometryConfig(iterations=iterations, sh_degree=1, sh_degree_interval=10, checkpoint_every=0,
                          densify=DensifyConfig(**densify))


def _pipeline(cfg: GeometryConfig) -> PipelineConfig:
    """The whole config run_geometry records: these data and geometry sections, the torch runtime."""
    return PipelineConfig(runtime=TORCH_CONFIG, data=DATA, geometry=cfg)


def _run_steps(trainer: GeometryTrainer, n: int) -> list[int]:
    counts = []
    for _ in range(n):
        trainer.train_step()
        counts.append(len(trainer))
    return counts


def _assert_optimizer_states_follow(trainer: GeometryTrainer) -> None:
    for key, optimizer in trainer.optimizers.items():
        param = optimizer.param_groups[0]["params"][0]
        assert param is trainer.params[key]
        assert optimizer.state[param]["exp_avg"].shape == param.shape


def test_default_strategy_grows_with_our_rasterizer(tiny_scene: Path):
    scene = load_scene(tiny_scene, DATA)
    trainer = GeometryTrainer(scene, _cfg(30, refine_start_iter=4, refine_every=5, grow_grad2d=1e-6, prune_opa=0.0), DATA, TORCH)
    start = len(trainer)
    counts = _run_steps(trainer, 12)
    assert counts[-1] > start  # duplicated and split at iterations 5 and 10
    assert counts[4] == start and counts[5] > start  # nothing before the first refinement step
    _assert_optimizer_states_follow(trainer)
    assert trainer.strategy_state["grad2d"].shape == (len(trainer),)


def test_default_strategy_prunes_transparent_gaussians(tiny_scene: Path):
    scene = load_scene(tiny_scene, DATA)
    trainer = GeometryTrainer(scene, _cfg(30, refine_start_iter=4, refine_every=5, grow_grad2d=1e9, prune_opa=0.3), DATA, TORCH)
    start = len(trainer)
    counts = _run_steps(trainer, 6)
    assert counts[-1] < start  # every Gaussian starts at opacity 0.1 < 0.3
    _assert_optimizer_states_follow(trainer)


def test_max_gaussians_is_respected(tiny_scene: Path):
    scene = load_scene(tiny_scene, DATA)
    start = len(scene.points)
    trainer = GeometryTrainer(
        scene, _cfg(30, refine_start_iter=1, refine_every=2, grow_grad2d=1e-9, prune_opa=0.0, max_gaussians=start + 7), DATA, TORCH
    )
    assert max(_run_steps(trainer, 10)) == start + 7


def test_training_fits_the_held_out_views(tiny_scene: Path):
    scene = load_scene(tiny_scene, DATA)
    cfg = dataclasses.replace(_cfg(150, refine_start_iter=50, refine_every=50), lr_means=1.6e-3, lr_means_final=1.6e-5)
    trainer = GeometryTrainer(scene, cfg, DATA, TORCH)
    truths = [torch.from_numpy(load_image(c)) for c in scene.test_cameras]

    def test_psnr() -> float:
        renders = trainer.render_views(scene.test_cameras)
        return sum(psnr(r, t) for r, t in zip(renders, truths)) / len(truths)

    before = test_psnr()
    trainer.train(progress=False)
    after = test_psnr()
    assert after > before + 3.0, (before, after)


def _resume_cfg() -> GeometryConfig:
    # 40 iterations with SH growth (10), densification (every 5 from 5) and an opacity reset (15, 30).
    return _cfg(40, refine_start_iter=4, refine_every=5, reset_every=15, refine_stop_iter=35, grow_grad2d=2e-5)


def test_interrupted_then_resumed_run_equals_an_uninterrupted_one(tiny_scene: Path, tmp_path: Path):
    cfg = _resume_cfg()
    straight = run_geometry(tiny_scene, tmp_path / "straight", _pipeline(cfg), TORCH, progress=False)
    reference = torch.load(tmp_path / "straight" / "geometry" / "checkpoint.pt", weights_only=True)

    def stop_halfway(step: int) -> None:
        if step == 20:
            raise KeyboardInterrupt

    run = RunFolder(tmp_path / "resumed")
    with pytest.raises(KeyboardInterrupt):
        run_geometry(tiny_scene, run.root, _pipeline(cfg), TORCH, on_step=stop_halfway, progress=False)
    assert run.stage_status("geometry") == "interrupted"
    halfway = torch.load(run.root / "geometry" / "checkpoint.pt", weights_only=True)
    assert halfway["step"] == 20
    assert not (run.root / "geometry" / "point_cloud.ply").exists()

    resumed = run_geometry(tiny_scene, run.root, _pipeline(cfg), TORCH, resume=True, progress=False)
    final = torch.load(run.root / "geometry" / "checkpoint.pt", weights_only=True)
    assert final["step"] == reference["step"] == 40
    assert len(reference["params"]["means"]) != len(halfway["params"]["means"])  # densified after the interrupt
    for key, value in reference["params"].items():
        assert final["params"][key].shape == value.shape, key
        assert torch.allclose(final["params"][key], value, atol=1e-5, rtol=1e-5), key
    assert resumed["psnr"] == pytest.approx(straight["psnr"], abs=1e-3)
    assert run.is_complete("geometry")


def test_outputs_of_a_complete_run(tiny_scene: Path, tmp_path: Path):
    from sadgs.gaussians.ply import load_ply

    cfg = _cfg(12, refine_start_iter=4, refine_every=5, grow_grad2d=2e-5)
    metrics = run_geometry(tiny_scene, tmp_path / "run", _pipeline(cfg), TORCH, progress=False)
    stage = tmp_path / "run" / "geometry"
    on_disk = json.loads((stage / "metrics.json").read_text())
    assert on_disk["n_test_views"] == 2 and on_disk["psnr"] == pytest.approx(metrics["psnr"])
    assert on_disk["lpips"] is not None
    g = load_ply(stage / "point_cloud.ply")
    assert len(g) == metrics["n_gaussians"] and g.sh_degree == 1
    assert sorted(p.name for p in (stage / "renders").iterdir()) == ["view_00.png", "view_05.png"]
    assert (stage / "training_curve.png").stat().st_size > 1000
    assert metrics["backend"] == on_disk["backend"] == "torch" and on_disk["device"] == "cpu"
    run = RunFolder(tmp_path / "run")
    assert run.is_complete("geometry") and run.load_config().geometry.iterations == 12
    assert run.load_config().runtime == TORCH_CONFIG and run.load_config().data == DATA


def test_cli_overrides_and_errors(tiny_scene: Path, tmp_path: Path, capsys: pytest.CaptureFixture):
    from sadgs.cli import main

    out = tmp_path / "cli"
    with pytest.raises(SystemExit) as exc:
        main(["geometry", str(tiny_scene), "--out", str(out), "--preset", "demo", "--geometry.iterations", "10",
              "--runtime.backend", "torch", "--data.test-every", "5"])
    assert exc.value.code == 0
    recorded = RunFolder(out).load_config()
    assert recorded.geometry.iterations == 10 and recorded.preset == "demo" and recorded.runtime.backend == "torch"
    assert "sadgs geometry: device cpu, backend torch" in capsys.readouterr().out
    assert json.loads((out / "geometry" / "metrics.json").read_text())["iterations"] == 10

    with pytest.raises(SystemExit) as exc:
        main(["geometry", str(tiny_scene), "--out", str(tmp_path / "fresh"), "--resume"])
    assert exc.value.code == 2
    assert "no checkpoint to resume from" in capsys.readouterr().err

    with pytest.raises(SystemExit) as exc:
        main(["geometry", str(tiny_scene), "--geometry.iterations", "10"])
    assert exc.value.code == 2  # --out is required
    with pytest.raises(SystemExit) as exc:
        main(["geometry", str(tiny_scene), "--out", str(out), "--preset", "paper"])
    assert exc.value.code == 2
    assert "made with --preset demo, not paper" in capsys.readouterr().err


def test_ctrl_c_inside_an_iteration_checkpoints_exits_130_and_resumes_to_the_uninterrupted_result(
        tiny_scene: Path, tmp_path: Path):
    """A real SIGINT lands while iteration 3 renders its view: `sadgs geometry` finishes that iteration, writes
    its checkpoint, marks the stage interrupted and exits 130; rerun without --resume it refuses to overwrite;
    with --resume it ends with the splat of an uninterrupted run, byte for byte."""
    import subprocess
    import sys

    sadgs = str(Path(sys.executable).parent / "sadgs")
    flags = ["--geometry.iterations", "6", "--runtime.backend", "torch", "--data.test-every", "5"]
    reference, out = tmp_path / "reference", tmp_path / "ctrl_c"
    straight = subprocess.run([sadgs, "geometry", str(tiny_scene), "--out", str(reference), *flags],
                              capture_output=True, text=True, timeout=600)
    assert straight.returncode == 0, straight.stderr[-2000:]

    driver = Path(__file__).parents[1] / "helpers" / "interrupt_in_render.py"
    args = ["geometry", str(tiny_scene), "--out", str(out), *flags]
    pressed = subprocess.run([sys.executable, str(driver), "geometry", "3", *args], capture_output=True, text=True,
                             timeout=600)
    assert pressed.returncode == 130, pressed.stderr[-2000:]
    assert RunFolder(out).stage_status("geometry") == "interrupted"
    assert torch.load(out / "geometry" / "checkpoint.pt", weights_only=True)["step"] == 4

    again = subprocess.run([sadgs, *args], capture_output=True, text=True, timeout=600)
    assert again.returncode == 2 and "--resume" in again.stderr, again.stderr[-2000:]

    resumed = subprocess.run([sadgs, *args, "--resume"], capture_output=True, text=True, timeout=600)
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert RunFolder(out).is_complete("geometry")
    ply = Path("geometry") / "point_cloud.ply"
    assert (out / ply).read_bytes() == (reference / ply).read_bytes()
