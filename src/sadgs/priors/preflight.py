"""What the priors stage checks before any long work starts, each failure one line naming the value and the fix.

`sadgs run` calls `preflight_priors` before geometry trains, and `run_priors` calls it first thing, so a
wrong spec, a missing or corrupt checkpoint, a descriptions file that does not fit the masks or a VLM
server that is down fails in seconds, not after the geometry stage. Everything here reads headers, file
lists and small files only: no model is built and no tensor of a checkpoint is read (SAM2's input transforms,
which depend on the installed torch, are built once on an 8-px image).

Model files named without a folder (the `paper` preset's `sam:sam_vit_h_4b8939.pth`) are found in the
working directory or the weights folder (`sadgs.priors.weights`).

`auto` specs take what the capture brings: Gaussian Grouping's `object_mask/` or DEVA's
`Annotations/` as tracks, `descriptions.json` as descriptions; without them the error says what to pass.
"""

from __future__ import annotations

import contextlib
import dataclasses
from pathlib import Path

from sadgs.config import PriorsConfig, TextEncoderConfig
from sadgs.errors import SadgsError, input_error
from sadgs.priors.describers import parse_describer_spec
from sadgs.priors.vlm_openai import check_openai_server
from sadgs.priors.vlm_qwen import check_qwen_folder
from sadgs.priors.formats import read_descriptions
from sadgs.priors.masks import MaskSpec, parse_mask_spec
from sadgs.priors.sam_models import (
    check_sam2_checkpoint,
    check_sam2_route,
    check_sam_checkpoint,
    sam2_config_for,
    sam2_resolution_overrides,
)
from sadgs.priors.text_encoders import check_text_encoder, parse_encoder_name
from sadgs.priors.tracking import check_imported_masks
from sadgs.priors.weights import locate_weights
from sadgs.scene.types import Scene

MASK_FOLDERS = {"import-gg": "object_mask", "import-deva": "Annotations"}
"""A capture's own tracks, in the order `auto` looks for them (Gaussian Grouping's and `sadgs synth`'s
layout first, then DEVA's)."""
DESCRIPTIONS_FILE = "descriptions.json"


def resolve_specs(cfg: PriorsConfig, scene: Path) -> PriorsConfig:
    """Fill `auto` and bare specs in with the capture's own folders, so the run's config.json records what
    was used; a capture without them is a one-line error saying which spec to pass."""
    scene = Path(scene).expanduser().resolve()
    masks, describer = cfg.masks, cfg.describer
    if masks == "auto":
        found = next((kind for kind, folder in MASK_FOLDERS.items() if (scene / folder).is_dir()), None)
        if found is None:
            raise input_error(
                scene,
                f"no tracked masks in the capture ({' or '.join(f + '/' for f in MASK_FOLDERS.values())})",
                "pass --priors.masks sam2:<checkpoint.pt> (SAM2 automatic masks + tracking) or import-deva:<dir> / import-gg:<dir>",
            )
        masks = found
    if masks in MASK_FOLDERS:
        masks = f"{masks}:{scene / MASK_FOLDERS[masks]}"
    if describer == "auto":
        if not (scene / DESCRIPTIONS_FILE).is_file():
            raise input_error(
                scene,
                f"no {DESCRIPTIONS_FILE} in the capture",
                "pass --priors.describer qwen3-vl:<model dir> | openai:<base url> | file:<descriptions.json>",
            )
        describer = "file"
    if describer == "file":
        describer = f"file:{scene / DESCRIPTIONS_FILE}"
    return dataclasses.replace(cfg, masks=masks, describer=describer)


def normalized_specs(cfg: PriorsConfig, scene: Path) -> PriorsConfig:
    """The specs as a run records them, without touching any file: `auto`/bare filled in, paths absolute, a
    SAM2 release checkpoint's config named. Two spellings of the same priors normalise to the same strings."""
    cfg = resolve_specs(cfg, scene)
    masks = parse_mask_spec(cfg.masks)
    model = masks.kind in ("sam", "sam2")
    masks = dataclasses.replace(masks, path=locate_weights(masks.path) if model else masks.path.expanduser().resolve())
    if masks.kind == "sam2" and masks.config is None:
        with contextlib.suppress(SadgsError):
            masks = dataclasses.replace(masks, config=sam2_config_for(masks.path))
    describer = parse_describer_spec(cfg.describer)
    if describer.kind == "file":
        describer = dataclasses.replace(describer, target=str(Path(describer.target).expanduser().resolve()))
    elif describer.kind == "qwen3-vl":
        describer = dataclasses.replace(describer, target=str(locate_weights(describer.target)))
    video_checkpoint = cfg.video_checkpoint
    if video_checkpoint:
        path, _, config = video_checkpoint.partition(",")
        path = locate_weights(path)
        if not config:
            with contextlib.suppress(SadgsError):
                config = sam2_config_for(path)
        video_checkpoint = f"{path},{config}" if config else str(path)
    return dataclasses.replace(cfg, masks=str(masks), describer=str(describer), video_checkpoint=video_checkpoint)


def preflight_priors(cfg: PriorsConfig, scene: Scene, text_encoder: TextEncoderConfig | None = None) -> PriorsConfig:
    """Resolve and check everything the priors stage needs before it starts; returns the resolved config
    (absolute paths, the SAM2 config named). `text_encoder`, the anchors' encoder, is checked when given.

    Syntax comes first (all specs), then files and servers, cheapest first."""
    cfg = normalized_specs(cfg, scene.root)
    masks = parse_mask_spec(cfg.masks)
    describer = parse_describer_spec(cfg.describer)
    sam2_resolution_overrides(cfg.sam2_image_size)
    if cfg.video_checkpoint and masks.kind != "sam":
        raise SadgsError(
            f"--priors.video-checkpoint {cfg.video_checkpoint}: only sam: masks use a separate video predictor "
            f"({masks.kind} does not); drop the flag"
        )
    if text_encoder is not None:
        parse_encoder_name(text_encoder.name)
    if not scene.train_cameras:
        raise SadgsError(f"{scene.root}: no training images")

    masks = dataclasses.replace(masks, path=masks.path.resolve())
    video_checkpoint = cfg.video_checkpoint
    mask_ids: set[int] | None = None
    if masks.kind == "sam2":
        check_sam2_route()
        masks = dataclasses.replace(masks, config=check_sam2_checkpoint(masks.path, masks.config))
    elif masks.kind == "sam":
        check_sam_checkpoint(masks.path)
        if video_checkpoint:
            check_sam2_route()
            path, _, config = video_checkpoint.partition(",")
            video_checkpoint = f"{path},{check_sam2_checkpoint(Path(path), config or None)}"
    else:
        mask_ids = check_imported_masks(masks.path, scene.cameras)

    if describer.kind in ("file", "qwen3-vl"):
        describer = dataclasses.replace(describer, target=str(Path(describer.target).expanduser().resolve()))
    if describer.kind == "file":
        written = read_descriptions(describer.target)
        if mask_ids is not None:
            check_described_ids(Path(describer.target), set(written), mask_ids, masks)
    elif describer.kind == "qwen3-vl":
        check_qwen_folder(Path(describer.target))
    else:
        check_openai_server(describer.target, cfg)

    if text_encoder is not None:
        check_text_encoder(text_encoder)
    return dataclasses.replace(cfg, masks=str(masks), describer=str(describer), video_checkpoint=video_checkpoint)


def check_described_ids(path: Path, written: set[int], mask_ids: set[int], masks: MaskSpec) -> None:
    """A descriptions file must describe tracks of the imported masks: keyed by their ids, or, for DEVA's
    long ids, by the 1..K that sadgs renumbers them to."""
    known = mask_ids
    if masks.kind == "import-deva" and not written <= mask_ids:
        known = set(range(1, len(mask_ids) + 1))
    unknown = sorted(written - known)
    if unknown:
        raise input_error(
            path,
            f"describes track ids {unknown[:10]}{' …' if len(unknown) > 10 else ''} that the masks in {masks.path} do not contain",
            "key the file by the masks' ids",
        )
