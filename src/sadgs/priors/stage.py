"""The priors stage: tracked masks → descriptions → consensus anchors, written into RUN/priors/.

Outputs (registered with the run's manifest, so an interrupted stage is not marked complete):
    priors/masks/<stem>.png        16-bit track ids at the training resolution, one per training image
    priors/descriptions.json       descriptions file (track id → [{"view", "text"}])
    priors/descriptions_log.json   rejected VLM answers, tracks without descriptions, tracking events
    priors/tracks_preview.png      a few views with their track ids in colour
    priors/anchors.json, anchors.safetensors, anchor_similarity.png   (sadgs.priors.anchors)
"""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import TYPE_CHECKING, Sequence

import numpy as np
from tqdm import tqdm

from sadgs.config import PipelineConfig, PriorsConfig
from sadgs.errors import SadgsError
from sadgs.io import write_json
from sadgs.priors.describe import AnswerCache, describe_tracks, descriptions_from_file, outlined_crop, select_views
from sadgs.priors.describers import build_describer, parse_describer_spec
from sadgs.priors.formats import write_descriptions, write_track_mask
from sadgs.priors.masks import MaskSpec, parse_mask_spec
from sadgs.priors.preflight import preflight_priors
from sadgs.priors.tracking import TrackBook, compact_tracks, frame_order, id_maps, import_tracks, track
from sadgs.run_folder import RunFolder, text_cache_dir

if TYPE_CHECKING:
    import torch

    from sadgs.priors.text_encoders import TextEncoder
    from sadgs.runtime import Runtime


def tracked_masks(
    cameras: Sequence, spec: MaskSpec, cfg: PriorsConfig, workdir: Path, device: torch.device | str
) -> tuple[list[np.ndarray], dict[int, int], list[int], dict]:
    """Track id maps per camera (in the cameras' order), imported id → sadgs id, tracking order, stats;
    SAM/SAM2 run on `device` (the runtime's)."""
    centers = np.stack([c.center for c in cameras]) if cameras else np.zeros((0, 3))
    order, is_video = frame_order(centers, cfg.video_jump_ratio)
    stats: dict = {"frame_order": "name" if is_video else "nearest-neighbour chain"}
    if spec.imported:
        maps, mapping = import_tracks(
            spec.path, spec.kind, [Path(c.name).stem for c in cameras], [(c.width, c.height) for c in cameras]
        )
        return maps, mapping, order, stats

    from sadgs.priors.masks import detect, segments
    from sadgs.priors.sam_models import build_sam2_model, build_sam_model, sam2_generator, sam_generator
    from sadgs.priors.tracking import Sam2Propagator
    from sadgs.scene import load_image

    frames = [(np.clip(load_image(cameras[i]), 0, 1) * 255).round().astype(np.uint8) for i in tqdm(order, desc="priors: load images")]
    sizes = {f.shape[:2] for f in frames}
    if len(sizes) > 1:
        raise SadgsError(
            f"{spec.path}: tracking needs one image size, the scene has {len(sizes)} ({sorted(sizes)[:3]}); "
            "track elsewhere and import the masks (import-deva:/import-gg:)"
        )
    detect_every = cfg.detect_every
    if spec.kind == "sam2":
        generator = sam2_generator(build_sam2_model(spec.path, spec.config, device, image_size=cfg.sam2_image_size), cfg)
        video = (spec.path, spec.config)
    else:
        generator = sam_generator(build_sam_model(spec.path, device), cfg)
        video = None
        if cfg.video_checkpoint:
            path, _, config = cfg.video_checkpoint.partition(",")
            video = (Path(path).expanduser(), config or None)
    if video is not None:
        predictor = build_sam2_model(video[0], video[1], device, video=True, image_size=cfg.sam2_image_size)
        propagate = Sam2Propagator(predictor, frames, workdir)
    else:
        detect_every = 1
        propagate = None
    book = TrackBook.from_config(cfg, frames[0].shape[0] * frames[0].shape[1])
    bar = tqdm(total=len(frames), desc="priors: track")
    try:
        per_frame = track(
            len(frames),
            lambda t: list(segments(detect(generator, frames[t], cfg)).values()),
            propagate if propagate is not None else _carry_previous,
            book,
            detect_every,
            progress=lambda n: (bar.update(n), bar.set_postfix(tracks=book.next_id - 1)),
        )
    finally:
        bar.close()
        if propagate is not None:
            propagate.close()
    h, w = frames[0].shape[:2] if frames else (0, 0)
    ordered, _ = compact_tracks(id_maps(per_frame, (h, w)))
    back: list[np.ndarray] = [np.zeros(0)] * len(cameras)
    for position, camera_index in enumerate(order):
        back[camera_index] = ordered[position]
    stats["events"] = {kind: sum(1 for e in book.events if e[1] == kind) for kind in ("new", "merge", "reenter", "retire")}
    return back, {}, order, stats


def _carry_previous(start: int, masks: dict, n: int) -> list[dict]:
    """No video predictor: the next frame starts from the previous frame's masks (used with detect_every=1)."""
    return [dict(masks) for _ in range(n)]


def run_priors(scene_path: Path, run: RunFolder, cfg: PipelineConfig, runtime: Runtime) -> dict:
    """Build the priors of one scene into `run` on the runtime's device; returns the stage metrics.
    Everything checkable is checked (`preflight_priors`) before the stage is marked running."""
    from sadgs.priors.text_encoders import get_text_encoder
    from sadgs.scene import load_image, load_scene

    scene = load_scene(Path(scene_path), cfg.data)
    pcfg = preflight_priors(cfg.priors, scene, cfg.text_encoder)
    spec = parse_mask_spec(pcfg.masks)
    describer_spec = parse_describer_spec(pcfg.describer)
    cameras = scene.train_cameras
    out_dir = run.stage_dir("priors")
    mask_dir = out_dir / "masks"
    with run.stage("priors") as record:
        maps, id_mapping, order, stats = tracked_masks(cameras, spec, pcfg, out_dir, runtime.device)
        max_id = max((int(m.max()) for m in maps), default=0)
        if max_id >= 1 << 16:
            raise SadgsError(f"{spec.path}: track id {max_id} does not fit a 16-bit mask (import DEVA masks with import-deva:)")
        stems = {Path(c.name).stem for c in cameras}
        for stale in mask_dir.glob("*.png") if mask_dir.is_dir() else []:
            if stale.stem not in stems:
                stale.unlink()
        for camera, ids in zip(tqdm(cameras, desc="priors: write masks"), maps):
            record.output(mask_dir / f"{Path(camera.name).stem}.png")
            write_track_mask(mask_dir / f"{Path(camera.name).stem}.png", ids, bits=16)

        plot_tracks(cameras, maps, order, load_image, record.output(out_dir / "tracks_preview.png"))
        track_ids = sorted({int(v) for m in maps for v in np.unique(m) if v != 0})
        log: dict = {"tracking": stats, "rejected": []}
        if describer_spec.kind == "file":
            descriptions = descriptions_from_file(Path(describer_spec.target), track_ids, id_mapping)
            asked = cached = 0
        else:
            views = representative_views(cameras, maps, order, track_ids, pcfg, load_image)
            describer = build_describer(describer_spec, pcfg, runtime.device)
            cache = AnswerCache(Path(pcfg.cache_dir) if pcfg.cache_dir else out_dir / "vlm_cache")
            with tqdm(total=sum(len(v) for v in views.values()), desc="priors: describe") as bar:
                result = describe_tracks(views, describer, pcfg, cache, progress=bar.update)
            descriptions, asked, cached = result.tracks, result.asked, result.cached
            log["rejected"] = result.log
        missing = [t for t in track_ids if t not in descriptions]
        if missing:
            warnings.warn(f"{len(missing)} of {len(track_ids)} tracks have no description (ids {missing[:10]}); they get no anchor")
        if not descriptions:
            raise SadgsError(f"{pcfg.describer}: no track got a usable description (see {out_dir / 'descriptions_log.json'})")
        write_json(record.output(out_dir / "descriptions_log.json"), log)
        write_descriptions(record.output(out_dir / "descriptions.json"), descriptions)

        # the run's text cache: the semantic stage embeds the same description texts again
        encoder = get_text_encoder(cfg.text_encoder, text_cache_dir(run.root), runtime.device)
        for path in build_and_save_anchors(descriptions, cfg, out_dir, encoder):
            record.output(path)
        record.metrics.update(
            tracks=len(track_ids),
            described_tracks=len(descriptions),
            descriptions=sum(len(v) for v in descriptions.values()),
            rejected_answers=len(log["rejected"]),
            vlm_requests=asked,
            vlm_cached=cached,
            frame_order=stats["frame_order"],
            device=str(runtime.device),
        )
        return dict(record.metrics)


def representative_views(cameras, maps, order, track_ids, cfg: PriorsConfig, load_image) -> dict[int, list]:
    """Per track, up to `views_per_track` outlined crops (view name, PIL image), each image loaded once."""
    if not track_ids:
        return {}
    k = max(track_ids) + 1
    areas = np.stack([np.bincount(maps[i].ravel(), minlength=k)[:k] for i in order])  # (frames in order, ids)
    wanted: dict[int, list[int]] = {}
    for track_id in track_ids:
        positions = select_views(areas[:, track_id], cfg.views_per_track, cfg.min_view_pixels)
        wanted[track_id] = [order[p] for p in positions]
    by_camera: dict[int, list[int]] = {}
    for track_id, camera_indices in wanted.items():
        for index in camera_indices:
            by_camera.setdefault(index, []).append(track_id)
    crops: dict[tuple[int, int], object] = {}
    for index in tqdm(sorted(by_camera), desc="priors: crops"):
        image = (np.clip(load_image(cameras[index]), 0, 1) * 255).round().astype(np.uint8)
        for track_id in by_camera[index]:
            crops[(track_id, index)] = outlined_crop(image, maps[index] == track_id, cfg)
    return {t: [(cameras[i].name, crops[(t, i)]) for i in wanted[t]] for t in track_ids if wanted[t]}


def plot_tracks(cameras, maps, order, load_image, path: Path, n_views: int = 8) -> None:
    """Views spread along the tracking order with their track ids in colour: one look shows whether ids
    stay the same across views."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from sadgs.io import write_figure

    picks = [order[int(round(p))] for p in np.linspace(0, len(order) - 1, min(n_views, len(order)))]
    palette = np.random.default_rng(0).uniform(0.2, 1.0, size=(max(int(m.max()) for m in maps) + 1, 3))
    palette[0] = 0
    cols = min(4, len(picks))
    rows = -(-len(picks) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 3.2 * rows * cameras[0].height / cameras[0].width + 0.4), squeeze=False)
    for ax in axes.ravel():
        ax.axis("off")
    for ax, index in zip(axes.ravel(), picks):
        ids = maps[index]
        image = np.clip(load_image(cameras[index]), 0, 1)
        overlay = np.where(ids[..., None] > 0, 0.45 * image + 0.55 * palette[ids], image)
        ax.imshow(overlay)
        for track_id in np.unique(ids):
            ys, xs = np.nonzero(ids == track_id)
            if track_id and len(ys) > 0.002 * ids.size:
                ax.text(xs.mean(), ys.mean(), str(track_id), color="white", fontsize=7, ha="center", va="center")
        ax.set_title(cameras[index].name, fontsize=8)
    fig.suptitle(f"tracked ids in {len(picks)} of {len(order)} views (same colour = same track)", fontsize=9)
    fig.tight_layout()
    write_figure(path, fig, dpi=100)


def build_and_save_anchors(descriptions: dict, cfg: PipelineConfig, out_dir: Path, encoder: TextEncoder) -> list[Path]:
    """Consensus anchors from the descriptions (sadgs.priors.anchors), embedded by `encoder`."""
    from sadgs.priors import anchors as anchor_module

    anchors = anchor_module.build_anchors(descriptions, encoder, cfg.anchors)
    anchor_module.save_anchors(anchors, out_dir)
    print(anchor_module.consensus_summary(anchors), flush=True)
    anchor_module.plot_anchor_similarity(anchors, out_dir / "anchor_similarity.png", cfg.anchors.similarity_mark)
    return [out_dir / "anchors.json", out_dir / "anchors.safetensors", out_dir / "anchor_similarity.png"]
