"""The SAM and SAM2 models behind `--priors.masks sam:` / `sam2:`: checkpoint checks that name the file and the fix,
model building on any device (SAM2's input transforms built eagerly, since torch 2.16 removed torch.jit.script),
and their automatic mask generators wrapped as `masks.MaskGenerator`s."""

from __future__ import annotations

import importlib.util
import pickle
import zipfile
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterator

import numpy as np

from sadgs.config import PriorsConfig
from sadgs.errors import SadgsError, first_line, input_error
from sadgs.priors.masks import SAM2_CHECKPOINTS_URL, SAM_CHECKPOINTS_URL
from sadgs.priors.weights import weights_dir

if TYPE_CHECKING:
    import torch

SAM2_SIZE_CODES = {"tiny": "t", "small": "s", "base_plus": "b+", "large": "l"}
SAM_WIDTHS = {"vit_b": 768, "vit_l": 1024, "vit_h": 1280}
"""Image-encoder width of the original SAM's three architectures (segment_anything's build_sam_vit_*)."""


def _amg_records_to_arrays(records: list[dict], shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    if not records:
        return np.zeros((0, *shape), dtype=bool), np.zeros(0, dtype=np.float32)
    masks = np.stack([np.asarray(r["segmentation"], dtype=bool) for r in records])
    scores = np.asarray([float(r["predicted_iou"]) * float(r["stability_score"]) for r in records], dtype=np.float32)
    return masks, scores


def _amg_kwargs(cfg: PriorsConfig) -> dict:
    return dict(
        points_per_side=cfg.points_per_side,
        points_per_batch=cfg.points_per_batch,
        pred_iou_thresh=cfg.pred_iou_thresh,
        stability_score_thresh=cfg.stability_score_thresh,
        box_nms_thresh=cfg.box_nms_thresh,
        crop_n_layers=cfg.crop_n_layers,
        crop_n_points_downscale_factor=cfg.crop_n_points_downscale_factor,
        output_mode="binary_mask",
    )


@dataclass
class AmgGenerator:
    """Wraps SAM's or SAM2's automatic mask generator (same record format)."""

    amg: object

    def generate(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        import torch

        with torch.inference_mode():
            records = self.amg.generate(np.ascontiguousarray(image))  # type: ignore[attr-defined]
        return _amg_records_to_arrays(records, image.shape[:2])


def sam2_config_for(checkpoint: Path) -> str:
    """The packaged SAM2 config that matches a release checkpoint's name (sam2.1_hiera_large.pt → ..._l.yaml)."""
    stem = checkpoint.stem
    for size, code in SAM2_SIZE_CODES.items():
        for version in ("sam2.1", "sam2"):
            if stem == f"{version}_hiera_{size}":
                return f"configs/{version}/{version}_hiera_{code}.yaml"
    raise input_error(
        checkpoint,
        "cannot tell which SAM2 config matches this checkpoint name",
        "name it in the spec: sam2:<checkpoint>,configs/sam2.1/sam2.1_hiera_l.yaml",
    )


def read_checkpoint(path: Path, what: str) -> Any:
    """A torch checkpoint's contents, without reading its tensors where possible (a zip checkpoint is
    memory-mapped, so checking a 900 MB file costs milliseconds); unreadable files are a one-line error."""
    import torch

    try:
        # legacy (non-zip) checkpoints cannot be memory-mapped: they are read whole
        return torch.load(path, map_location="cpu", weights_only=True, mmap=zipfile.is_zipfile(path))
    except (RuntimeError, OSError, EOFError, ValueError, KeyError, IndexError, pickle.UnpicklingError) as exc:
        raise input_error(
            path, f"not a readable {what} checkpoint ({first_line(exc, 100)})", "the file is corrupt or truncated: download it again"
        ) from None


def _sam2_package() -> Path:
    """The installed sam2 package's folder (its configs live there)."""
    try:
        import sam2
    except ImportError:
        raise SadgsError("SAM2 masks need the `sam2` package (pip install 'sadgs[sam]')") from None
    return Path(sam2.__file__).parent


def check_sam2_checkpoint(checkpoint: Path, config: str | None) -> str:
    """Check a SAM2 checkpoint and its config before any model is built; returns the config name.

    The file must exist and read as a SAM2 state dict, the config (given, or inferred from a release file
    name) must be one the installed sam2 package ships, and the image encoder's width and depth stated by
    the config must be those of the checkpoint, so that a tiny checkpoint with a large config fails here."""
    if not checkpoint.is_file():
        raise input_error(
            checkpoint,
            "SAM2 checkpoint not found",
            f"download e.g. sam2.1_hiera_large.pt from {SAM2_CHECKPOINTS_URL} into {weights_dir()}, or give its path as sam2:<file>",
        )
    config = config or sam2_config_for(checkpoint)
    package = _sam2_package()
    config_file = next((package / name for name in (config, f"{config}.yaml") if (package / name).is_file()), None)
    if config_file is None:
        raise SadgsError(
            f"{config}: not a SAM2 config of the installed sam2 (use one packaged with sam2, e.g. configs/sam2.1/sam2.1_hiera_l.yaml)"
        )
    state = read_checkpoint(checkpoint, "SAM2")
    weights = state.get("model") if isinstance(state, dict) else None
    patch = weights.get("image_encoder.trunk.patch_embed.proj.weight") if isinstance(weights, dict) else None
    if patch is None:
        raise input_error(checkpoint, "not a SAM2 checkpoint (no image encoder weights under 'model')", "give a SAM2 release checkpoint")
    import inspect

    from omegaconf import OmegaConf
    from sam2.modeling.backbones.hieradet import Hiera

    trunk = OmegaConf.load(config_file).model.image_encoder.trunk
    defaults = inspect.signature(Hiera).parameters  # what a config leaves out, Hiera's own defaults fill in
    stated = (int(trunk.get("embed_dim", defaults["embed_dim"].default)), sum(trunk.get("stages", defaults["stages"].default)))
    blocks = 1 + max((int(k.split(".")[3]) for k in weights if k.startswith("image_encoder.trunk.blocks.")), default=-1)
    found = (int(patch.shape[0]), blocks)
    if found != stated:
        raise input_error(
            checkpoint,
            f"does not match SAM2 config {config} (checkpoint: {found[0]}-d, {found[1]} blocks; config: {stated[0]}-d, {stated[1]} blocks)",
            "pass the matching config: sam2:<checkpoint>,<config>",
        )
    return config


def sam2_resolution_overrides(image_size: int | None) -> list[str]:
    """Hydra overrides that run SAM2 at another input size (the memory attention's RoPE grid follows)."""
    if image_size is None:
        return []
    if image_size % 64 or image_size < 128:
        raise SadgsError(f"--priors.sam2-image-size {image_size}: must be a multiple of 64, at least 128")
    grid = image_size // 16
    return [
        f"++model.image_size={image_size}",
        f"++model.memory_attention.layer.self_attention.feat_sizes=[{grid},{grid}]",
        f"++model.memory_attention.layer.cross_attention.feat_sizes=[{grid},{grid}]",
    ]


def build_sam2_model(
    checkpoint: Path, config: str | None, device: torch.device | str, *, video: bool = False, image_size: int | None = None
):
    """Build SAM2 (image model, or the video predictor) on the runtime's device from a checkpoint and
    config on the user's disk."""
    config = check_sam2_checkpoint(checkpoint, config)
    from sam2.build_sam import build_sam2, build_sam2_video_predictor

    builder = build_sam2_video_predictor if video else build_sam2
    try:
        return builder(config, str(checkpoint), device=str(device), hydra_overrides_extra=sam2_resolution_overrides(image_size))
    except (RuntimeError, KeyError) as exc:
        raise input_error(checkpoint, f"does not match SAM2 config {config} ({first_line(exc, 160)})", "pass the matching config") from None


@contextmanager
def eager_sam2_transforms() -> Iterator[None]:
    """While sam2 builds an image predictor, give it its input transforms run eagerly.

    sam2 1.1.0's `SAM2Transforms` wraps its resize and normalisation in `torch.jit.script`, which torch 2.16
    removed (AttributeError). The eager module computes the same numbers on every torch; only the predictor
    module's reference to the class is swapped, for the duration of the block, and put back after it."""
    import sam2.sam2_image_predictor as predictor_module
    import torch.nn as nn
    from sam2.utils.transforms import SAM2Transforms
    from torchvision.transforms import Normalize, Resize, ToTensor

    class EagerSAM2Transforms(SAM2Transforms):
        def __init__(self, resolution: int, mask_threshold: float, max_hole_area: float = 0.0,
                     max_sprinkle_area: float = 0.0) -> None:
            nn.Module.__init__(self)  # SAM2Transforms.__init__ would script the pipeline below
            self.resolution = resolution
            self.mask_threshold = mask_threshold
            self.max_hole_area = max_hole_area
            self.max_sprinkle_area = max_sprinkle_area
            self.mean = [0.485, 0.456, 0.406]  # ImageNet statistics, as SAM2 was trained
            self.std = [0.229, 0.224, 0.225]
            self.to_tensor = ToTensor()
            self.transforms = nn.Sequential(Resize((resolution, resolution)), Normalize(self.mean, self.std))

    original = getattr(predictor_module, "SAM2Transforms", None)
    if original is None:  # a sam2 whose predictor builds its transforms some other way: nothing to swap
        yield
        return
    predictor_module.SAM2Transforms = EagerSAM2Transforms
    try:
        yield
    finally:
        predictor_module.SAM2Transforms = original


def check_sam2_route() -> None:
    """Build the torch-dependent parts of sam2's image predictor (its input transforms, on an 8-px image)
    without a model, so that a sam2 that cannot run on the installed torch is one line naming both versions
    before any stage starts, not a traceback after geometry has trained."""
    import importlib.metadata
    import types

    import torch

    _sam2_package()
    try:
        from sam2.automatic_mask_generator import SAM2AutomaticMaskGenerator  # noqa: F401  (what the route calls)
        from sam2.build_sam import build_sam2, build_sam2_video_predictor  # noqa: F401
        from sam2.sam2_image_predictor import SAM2ImagePredictor

        with eager_sam2_transforms():
            predictor = SAM2ImagePredictor(types.SimpleNamespace(image_size=64))
        predictor._transforms(np.zeros((8, 8, 3), dtype=np.uint8))
    except Exception as exc:  # any failure here is a version mismatch: the route has no input yet
        raise SadgsError(
            f"sam2 {importlib.metadata.version('sam2')} does not run on torch {torch.__version__} ({first_line(exc, 160)}); "
            "install the versions sadgs was tested with (pip install -c constraints.txt, from the sadgs repository) "
            "or pass --priors.masks import-deva:<dir> / import-gg:<dir>"
        ) from None


def sam2_generator(model, cfg: PriorsConfig) -> AmgGenerator:
    from sam2.automatic_mask_generator import SAM2AutomaticMaskGenerator

    with eager_sam2_transforms():
        amg = SAM2AutomaticMaskGenerator(model, **_amg_kwargs(cfg))
    # SAM2ImagePredictor hard-codes the feature sizes of a 1024-px input; derive them from the model's size
    side = model.image_size // 4
    amg.predictor._bb_feat_sizes = [(side, side), (side // 2, side // 2), (side // 4, side // 4)]
    return AmgGenerator(amg)


def check_sam_checkpoint(checkpoint: Path) -> str:
    """Check a SAM checkpoint before the model is built; returns its architecture (`vit_h` unless the file
    name says `vit_l` / `vit_b`), whose width the checkpoint's patch embedding must have."""
    if not checkpoint.is_file():
        raise input_error(
            checkpoint, "SAM checkpoint not found",
            f"download sam_vit_h_4b8939.pth from {SAM_CHECKPOINTS_URL} into {weights_dir()}, or pass --priors.masks sam:<file>",
        )
    if importlib.util.find_spec("segment_anything") is None:
        raise SadgsError("SAM masks need the `segment-anything` package (pip install 'sadgs[sam]')")
    arch = next((a for a in SAM_WIDTHS if a in checkpoint.name), "vit_h")
    state = read_checkpoint(checkpoint, "SAM")
    patch = state.get("image_encoder.patch_embed.proj.weight") if isinstance(state, dict) else None
    if patch is None:
        raise input_error(
            checkpoint, "not a SAM checkpoint (no image encoder weights)", f"download sam_vit_h_4b8939.pth from {SAM_CHECKPOINTS_URL}"
        )
    if int(patch.shape[0]) != SAM_WIDTHS[arch]:
        raise input_error(
            checkpoint,
            f"holds a {int(patch.shape[0])}-d image encoder, not SAM {arch} ({SAM_WIDTHS[arch]}-d)",
            "name the file after its architecture (sam_vit_b…, sam_vit_l…, sam_vit_h…)",
        )
    return arch


def build_sam_model(checkpoint: Path, device: torch.device | str):
    """Build the original SAM (ViT-H by default; ViT-L/B when the file name says so) on the runtime's device."""
    arch = check_sam_checkpoint(checkpoint)
    from segment_anything import sam_model_registry

    try:
        model = sam_model_registry[arch](checkpoint=str(checkpoint))
    except (RuntimeError, KeyError) as exc:
        raise input_error(checkpoint, f"not a SAM {arch} checkpoint ({first_line(exc, 160)})") from None
    return model.to(device).eval()


def sam_generator(model, cfg: PriorsConfig) -> AmgGenerator:
    from segment_anything import SamAutomaticMaskGenerator

    return AmgGenerator(SamAutomaticMaskGenerator(model, **_amg_kwargs(cfg)))
