"""Automatic masks per image (SAM2 or the original SAM), deduplicated and painted into one id map.

A generator returns overlapping candidate masks with scores. `masks_to_id_map` turns them into one
H×W id map without per-pixel Python loops:
  1. drop speckles and whole-frame masks by area;
  2. compute all pairwise overlaps at once on a box-averaged grid (`mask_grid`, one matrix product);
  3. greedy NMS in score order on those matrices: duplicates (IoU) and parts of a kept mask
     (containment) are suppressed;
  4. paint the survivors larger first, smaller on top, so that small objects lying on large ones
     (a cup on a table) keep their pixels.
"""

from __future__ import annotations

import importlib.util
import math
import pickle
import zipfile
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterator, Protocol

import numpy as np

from sadgs.config import PriorsConfig
from sadgs.errors import SadgsError, first_line, input_error
from sadgs.priors.weights import weights_dir

if TYPE_CHECKING:
    import torch

SAM2_CHECKPOINTS_URL = "https://github.com/facebookresearch/sam2#download-checkpoints"
SAM_CHECKPOINTS_URL = "https://github.com/facebookresearch/segment-anything#model-checkpoints"
SAM2_SIZE_CODES = {"tiny": "t", "small": "s", "base_plus": "b+", "large": "l"}
SAM_WIDTHS = {"vit_b": 768, "vit_l": 1024, "vit_h": 1280}
"""Image-encoder width of the original SAM's three architectures (segment_anything's build_sam_vit_*)."""


# ---- overlaps and NMS ------------------------------------------------------------------------------


def grid_cell(shape: tuple[int, int], resolution: int) -> int:
    """Side in pixels of the square grid cells that give `resolution` cells along the longer side."""
    return max(1, math.ceil(max(shape) / max(1, resolution)))


def mask_grid(masks: np.ndarray, resolution: int) -> np.ndarray:
    """(N, H, W) bool → (N, cells) float32 coverage fractions on a grid with `resolution` cells along the
    longer side (box sums with torch's pooling, in chunks so memory stays at a few full-size masks).
    Border cells that overhang the image count their outside pixels as empty."""
    import torch
    import torch.nn.functional as F

    masks = np.asarray(masks, dtype=bool)
    n, h, w = masks.shape
    f = grid_cell((h, w), resolution)
    gh, gw = math.ceil(h / f), math.ceil(w / f)
    out = np.empty((n, gh * gw), dtype=np.float32)
    chunk = max(1, (1 << 24) // max(1, h * w))
    for start in range(0, n, chunk):
        block = torch.from_numpy(masks[start : start + chunk]).to(torch.float32)[:, None]
        sums = F.avg_pool2d(block, f, stride=f, ceil_mode=True, divisor_override=1)
        out[start : start + chunk] = (sums / (f * f)).reshape(len(block), -1).numpy()
    return out


def grid_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU matrix (len(a), len(b)) between two sets of grids. Self-products stand in for the areas, so a
    mask has IoU exactly 1 with itself even where grid cells are partly covered."""
    inter = a @ b.T
    area_a = np.einsum("ij,ij->i", a, a)[:, None]
    area_b = np.einsum("ij,ij->i", b, b)[None, :]
    union = area_a + area_b - inter
    return np.where(union > 0, inter / np.maximum(union, 1e-12), 0.0)


def nms_masks(masks: np.ndarray, scores: np.ndarray, cfg: PriorsConfig) -> np.ndarray:
    """Indices of the masks kept by greedy IoU + containment NMS in descending score order."""
    return nms_grids(mask_grid(masks, cfg.nms_resolution), scores, cfg)


def nms_grids(grid: np.ndarray, scores: np.ndarray, cfg: PriorsConfig) -> np.ndarray:
    """`nms_masks` on precomputed grids: all overlaps from one matrix product, then a greedy pass over
    the masks (one vector operation per mask, none per pixel)."""
    n = len(grid)
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    inter = grid @ grid.T
    self_area = np.diag(inter).copy()
    union = self_area[:, None] + self_area[None, :] - inter
    iou = np.where(union > 0, inter / np.maximum(union, 1e-12), 0.0)
    inside = inter / np.maximum(self_area[:, None], 1e-12)  # inside[j, i]: fraction of j lying in i
    suppressed = np.zeros(n, dtype=bool)
    keep = []
    for i in np.argsort(-np.asarray(scores), kind="stable"):
        if suppressed[i]:
            continue
        keep.append(i)
        suppressed |= (iou[i] > cfg.nms_iou) | (inside[:, i] > cfg.nms_containment)
    return np.asarray(keep, dtype=np.int64)


def paint_id_map(masks: np.ndarray, min_pixels: int = 1) -> np.ndarray:
    """Paint masks into an int32 id map, larger first so smaller ones stay on top; ids 1..K by decreasing
    area, and masks left with fewer than `min_pixels` visible pixels are dropped."""
    masks = np.asarray(masks, dtype=bool)
    if masks.ndim != 3:
        raise ValueError(f"masks must be (N, H, W), got {masks.shape}")
    n, h, w = masks.shape
    areas = masks.reshape(n, -1).sum(axis=1)
    order = np.argsort(-areas, kind="stable")
    while True:
        # a mask hidden under smaller ones is dropped and the pass repeated, so what lay beneath shows again
        id_map = np.zeros((h, w), dtype=np.int32)
        for rank, index in enumerate(order, start=1):
            id_map[masks[index]] = rank
        visible = np.bincount(id_map.ravel(), minlength=len(order) + 1)[1:]
        if (visible >= max(1, min_pixels)).all():
            return id_map
        order = order[visible >= max(1, min_pixels)]


def masks_to_id_map(masks: np.ndarray, scores: np.ndarray, cfg: PriorsConfig) -> np.ndarray:
    """Candidate masks (N, H, W) with scores → one deduplicated id map (int32, 0 = background)."""
    masks = np.asarray(masks, dtype=bool)
    if masks.ndim != 3:
        raise ValueError(f"masks must be (N, H, W), got {masks.shape}")
    n, h, w = masks.shape
    if n == 0:
        return np.zeros((h, w), dtype=np.int32)
    min_pixels = max(1, int(round(cfg.min_mask_fraction * h * w)))
    grid = mask_grid(masks, cfg.nms_resolution)
    areas = grid.sum(axis=1, dtype=np.float64) * grid_cell((h, w), cfg.nms_resolution) ** 2  # exact pixel counts
    sized = np.flatnonzero((areas >= min_pixels - 0.5) & (areas <= cfg.max_mask_fraction * h * w))
    keep = sized[nms_grids(grid[sized], np.asarray(scores)[sized], cfg)]
    return paint_id_map(masks[keep], min_pixels)


def segments(id_map: np.ndarray) -> dict[int, np.ndarray]:
    """id → boolean mask for every non-zero id of a map."""
    return {int(i): id_map == i for i in np.unique(id_map) if i != 0}


# ---- generators -------------------------------------------------------------------------------------


class MaskGenerator(Protocol):
    def generate(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """uint8 H×W×3 image → (masks (N, H, W) bool, scores (N,))."""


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


@dataclass
class MaskSpec:
    """A parsed `--priors.masks` value."""

    kind: str
    """`sam2`, `sam`, `import-deva` or `import-gg`."""
    path: Path
    config: str | None = None

    @property
    def imported(self) -> bool:
        return self.kind.startswith("import-")

    def __str__(self) -> str:
        """The spec as `--priors.masks` takes it (what a run's config.json records)."""
        return f"{self.kind}:{self.path}" + (f",{self.config}" if self.config else "")


def parse_mask_spec(spec: str) -> MaskSpec:
    kind, _, rest = spec.partition(":")
    if kind == "sam2" and not rest:
        raise SadgsError(
            f"--priors.masks {spec!r}: SAM2 needs its checkpoint file: sam2:<checkpoint.pt>[,<config>] "
            f"(download e.g. sam2.1_hiera_large.pt from {SAM2_CHECKPOINTS_URL})"
        )
    if kind == "sam" and not rest:
        raise SadgsError(f"--priors.masks {spec!r}: SAM needs its checkpoint file: sam:<sam_vit_h_4b8939.pth> (from {SAM_CHECKPOINTS_URL})")
    if kind not in ("sam2", "sam", "import-deva", "import-gg") or not rest:
        raise SadgsError(
            f"--priors.masks {spec!r}: expected sam2:<checkpoint>[,<config>], sam:<checkpoint>, "
            "import-deva:<dir> or import-gg:<dir>"
        )
    if kind == "sam2":
        path, _, config = rest.partition(",")
        return MaskSpec(kind, Path(path).expanduser(), config or None)
    return MaskSpec(kind, Path(rest).expanduser())


def detect(generator: MaskGenerator, image: np.ndarray, cfg: PriorsConfig) -> np.ndarray:
    """One image → deduplicated id map."""
    masks, scores = generator.generate(image)
    return masks_to_id_map(masks, scores, cfg)
