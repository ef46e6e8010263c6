"""RGB 3D Gaussian Splatting training: the 3DGS recipe on our rasterizer, resumable bit for bit.

One view per iteration (a fresh permutation of the training views per epoch), loss
(1-λ)·L1 + λ·(1-SSIM), one Adam per parameter with the 3DGS learning rates (the means' rate times the scene
extent, decayed exponentially), SH degree raised every `sh_degree_interval`, densification by gsplat's
DefaultStrategy. Everything that decides the next iteration (parameters, Adam moments, strategy
statistics, step, RNG state) goes into the checkpoint, so an interrupted run resumes to the same result.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Iterator, Optional

import numpy as np
import torch
import torch.nn.functional as F

from sadgs.config import DataConfig, GeometryConfig, to_dict
from sadgs.errors import SadgsError, input_error
from sadgs.gaussians.model import Gaussians, num_sh_bases
from sadgs.geometry.densify import make_strategy, reset_opacity, reset_opacity_due
from sadgs.geometry.images import ImageCache
from sadgs.geometry.init import gaussians_from_points, seed_points
from sadgs.geometry.metrics import psnr, ssim
from sadgs.io import atomic_path
from sadgs.runtime import Runtime
from sadgs.scene.types import Camera, Scene
from sadgs.training import StepHook, run_training

CHECKPOINT_FORMAT = 1
PARAM_KEYS = ("means", "quats", "scales", "opacities", "sh0", "shN")
"""The `ParameterDict` keys gsplat's strategy expects (`scales` log, `opacities` logit)."""


def means_lr(cfg: GeometryConfig, extent: float, step: int) -> float:
    """3DGS's exponential decay of the means' learning rate from `lr_means` to `lr_means_final` (× extent)."""
    t = min(max(step / max(cfg.iterations, 1), 0.0), 1.0)
    return extent * math.exp((1 - t) * math.log(cfg.lr_means) + t * math.log(cfg.lr_means_final))


def active_sh_degree(cfg: GeometryConfig, step: int) -> int:
    return min(step // max(cfg.sh_degree_interval, 1), cfg.sh_degree)


class GeometryTrainer:
    """Holds the Gaussians, their optimizers and the densification state of one geometry run."""

    def __init__(self, scene: Scene, cfg: GeometryConfig, data_cfg: DataConfig, runtime: Runtime, *,
                 points_run: Optional[Any] = None, progress: bool = True):
        """`points_run`: the `sadgs.run_folder.RunFolder` whose RUN/points/ keeps (and offers again) points
        triangulated for the initialisation; without it they are triangulated in a temporary folder."""
        from sadgs.render import camera_tensors

        self.scene = scene
        self.cfg = cfg
        self.data_cfg = data_cfg
        self.runtime = runtime
        self.device = runtime.device
        self.cameras: list[Camera] = scene.train_cameras
        if not self.cameras:
            raise input_error(scene.root, "no training views (every image is a test view)",
                              "lower --data.test-every or shorten --data.test-list")
        self.images = ImageCache(self.cameras, data_cfg.max_cache_gb, scene.root, desc="training images")
        self.viewmats, self.Ks = camera_tensors(self.cameras, self.device)
        self.viewmats = self.viewmats.float()
        self.Ks = self.Ks.float()
        self.extent = float(scene.extent)

        torch.manual_seed(cfg.seed)
        seed = seed_points(scene, cfg, data_cfg, lambda i: np.round(self.images[i].numpy() * 255).astype(np.uint8),
                           run=points_run, progress=progress)
        self.init_report: dict[str, Any] = seed.report
        """Where the initial Gaussians came from (`sadgs.geometry.init.seed_points`), for the metrics."""
        g = gaussians_from_points(seed.points, seed.colors.astype(np.float32) / 255.0, cfg.sh_degree, cfg.init_opacity, cfg.init_knn)
        self._set_params({
            "means": g.means, "quats": g.quats, "scales": g.log_scales,
            "opacities": g.logit_opacities, "sh0": g.sh0, "shN": g.shN,
        })
        self.optimizers = self._make_optimizers()
        self.strategy = make_strategy(cfg.densify)
        self.strategy.check_sanity(self.params, self.optimizers)
        self.strategy_state: dict[str, Any] = self.strategy.initialize_state(scene_scale=self.extent)
        self.step = 0
        self.backend_used = runtime.backend
        """The rasterizer backend that ran, for the metrics."""
        self.history: list[dict[str, float]] = []
        self.train_seconds = 0.0
        self._window: list[tuple[float, float]] = []

    # ---- parameters ------------------------------------------------------------------------------------
    def _set_params(self, tensors: dict[str, torch.Tensor]) -> None:
        self.params = torch.nn.ParameterDict(
            {k: torch.nn.Parameter(tensors[k].to(self.device, torch.float32).contiguous()) for k in PARAM_KEYS}
        )

    def _base_lrs(self) -> dict[str, float]:
        c = self.cfg
        return {"means": means_lr(c, self.extent, 0), "quats": c.lr_quats, "scales": c.lr_scales,
                "opacities": c.lr_opacities, "sh0": c.lr_sh0, "shN": c.lr_shN}

    def _make_optimizers(self) -> dict[str, torch.optim.Adam]:
        """One Adam per parameter, its single param group named like the key (what gsplat's ops expect);
        eps 1e-15 as 3DGS."""
        lrs = self._base_lrs()
        return {k: torch.optim.Adam([{"params": [self.params[k]], "lr": lrs[k], "name": k}], eps=1e-15)
                for k in PARAM_KEYS}

    def gaussians(self) -> Gaussians:
        p = {k: v.detach().clone() for k, v in self.params.items()}
        return Gaussians(means=p["means"], quats=p["quats"], log_scales=p["scales"],
                         logit_opacities=p["opacities"], sh0=p["sh0"], shN=p["shN"])

    def __len__(self) -> int:
        return int(self.params["means"].shape[0])

    # ---- one iteration ---------------------------------------------------------------------------------
    def view_index(self, step: int) -> int:
        """Each epoch visits every training view once, in an order fixed by (seed, epoch): no RNG state."""
        n = len(self.cameras)
        epoch, position = divmod(step, n)
        order = torch.randperm(n, generator=torch.Generator().manual_seed(self.cfg.seed * 1_000_003 + epoch))
        return int(order[position])

    def background(self, step: int) -> torch.Tensor:
        if self.cfg.random_background:
            return torch.rand(3, generator=torch.Generator().manual_seed(self.cfg.seed * 7_919 + step + 1))
        return torch.tensor(self.cfg.background, dtype=torch.float32)

    def render(self, viewmats: torch.Tensor, Ks: torch.Tensor, width: int, height: int, sh_degree: int,
               background: torch.Tensor):
        from sadgs.render import rasterize

        p = self.params
        coeffs = torch.cat([p["sh0"], p["shN"]], dim=1)[:, : num_sh_bases(sh_degree)]
        return rasterize(
            p["means"], F.normalize(p["quats"], dim=-1), torch.exp(p["scales"]), torch.sigmoid(p["opacities"]),
            coeffs, viewmats, Ks, width, height, sh_degree=sh_degree,
            backgrounds=background.to(self.device).expand(viewmats.shape[0], 3), backend=self.runtime.backend,
        )

    def train_step(self) -> tuple[float, float]:
        """Run iteration `self.step`; return (loss, PSNR) of its view."""
        step, cfg = self.step, self.cfg
        self.optimizers["means"].param_groups[0]["lr"] = means_lr(cfg, self.extent, step)
        i = self.view_index(step)
        cam = self.cameras[i]
        target = self.images[i].to(self.device)
        out = self.render(self.viewmats[i : i + 1], self.Ks[i : i + 1], cam.width, cam.height,
                          active_sh_degree(cfg, step), self.background(step))
        meta = out.meta
        self.backend_used = str(meta.get("backend", self.runtime.backend))
        self.strategy.step_pre_backward(self.params, self.optimizers, self.strategy_state, step, meta)
        image = out.colors[0]
        l1 = torch.abs(image - target).mean()
        loss = (1 - cfg.ssim_lambda) * l1 + cfg.ssim_lambda * (1 - ssim(image, target))
        loss.backward()
        for optimizer in self.optimizers.values():
            optimizer.step()
            optimizer.zero_grad(set_to_none=True)
        self.strategy.step_post_backward(self.params, self.optimizers, self.strategy_state, step, meta, packed=False)
        if reset_opacity_due(cfg.densify, step):
            reset_opacity(self.params, self.optimizers, self.strategy_state, cfg.densify)
        self.step += 1
        with torch.no_grad():
            return float(loss.item()), psnr(image.detach(), target)

    # ---- the loop --------------------------------------------------------------------------------------
    def iteration(self) -> None:
        loss, step_psnr = self.train_step()
        self._record(loss, step_psnr)

    def postfix(self) -> dict[str, str]:
        last = self.history[-1] if self.history else None
        if last is None:
            return {"n": str(len(self))}
        return {"loss": f"{last['loss']:.4f}", "psnr": f"{last['psnr']:.2f}", "n": str(len(self))}

    def train(self, checkpoint_path: Optional[Path] = None, on_step: Optional[StepHook] = None,
              progress: bool = True) -> None:
        """Train up to `cfg.iterations` (`sadgs.training.run_training`: on Ctrl-C, or KeyboardInterrupt from
        `on_step`, a checkpoint of the last completed iteration, then KeyboardInterrupt)."""
        run_training(self, desc="geometry", total=self.cfg.iterations, checkpoint_path=checkpoint_path,
                     checkpoint_every=self.cfg.checkpoint_every, on_step=on_step, progress=progress)

    def _record(self, loss: float, step_psnr: float) -> None:
        """Average the per-iteration figures over windows of about 1/300 of the run, for the metrics."""
        log_every = max(1, self.cfg.iterations // 300)
        self._window.append((loss, step_psnr))
        if self.step % log_every == 0 or self.step == self.cfg.iterations:
            losses, psnrs = zip(*self._window)
            finite = [p for p in psnrs if math.isfinite(p)]
            self.history.append({"step": self.step, "loss": sum(losses) / len(losses),
                                 "psnr": sum(finite) / len(finite) if finite else float("nan"),
                                 "n_gaussians": len(self)})
            self._window = []

    # ---- checkpoints -----------------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        return {
            "format": CHECKPOINT_FORMAT,
            "step": self.step,
            "params": {k: v.detach().cpu().clone() for k, v in self.params.items()},
            "optimizers": {k: opt.state_dict() for k, opt in self.optimizers.items()},
            "strategy_state": {k: (v.detach().cpu().clone() if isinstance(v, torch.Tensor) else v)
                               for k, v in self.strategy_state.items()},
            "rng_torch": torch.get_rng_state(),
            "history": self.history,
            "window": self._window,
            "train_seconds": self.train_seconds,
            "geometry_config": to_dict(self.cfg),
            "data_config": to_dict(self.data_cfg),
        }

    def load_state_dict(self, state: dict[str, Any], source: Path | str = "checkpoint") -> None:
        if state.get("format") != CHECKPOINT_FORMAT:
            raise input_error(source, f"unknown checkpoint format {state.get('format')!r}", "start a fresh run")
        self._set_params(state["params"])
        self.optimizers = self._make_optimizers()
        for k, opt in self.optimizers.items():
            opt.load_state_dict(state["optimizers"][k])
        self.strategy_state = {k: (v.to(self.device) if isinstance(v, torch.Tensor) else v)
                               for k, v in state["strategy_state"].items()}
        torch.set_rng_state(state["rng_torch"])
        self.step = int(state["step"])
        self.history = list(state["history"])
        self._window = [tuple(w) for w in state["window"]]
        self.train_seconds = float(state["train_seconds"])

    def save_checkpoint(self, path: Path) -> None:
        with atomic_path(path) as tmp:
            torch.save(self.state_dict(), tmp)

    # ---- evaluation ------------------------------------------------------------------------------------
    @torch.no_grad()
    def render_views(self, cameras: list[Camera]) -> Iterator[torch.Tensor]:
        """(H, W, 3) renders in [0, 1] of `cameras` at the final SH degree, on the configured background."""
        from sadgs.render import camera_tensors

        if not cameras:
            return
        viewmats, Ks = camera_tensors(cameras, self.device)
        degree = active_sh_degree(self.cfg, self.step)
        background = torch.tensor(self.cfg.background, dtype=torch.float32)
        for j, cam in enumerate(cameras):
            out = self.render(viewmats[j : j + 1].float(), Ks[j : j + 1].float(), cam.width, cam.height, degree, background)
            yield out.colors[0].clamp(0, 1)


def load_checkpoint(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise input_error(path, "no checkpoint to resume from", "run without --resume to start training")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # a truncated or foreign file
        raise SadgsError(f"{path}: not a readable geometry checkpoint ({type(exc).__name__}: {exc})") from None
