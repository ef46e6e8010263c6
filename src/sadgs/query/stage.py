"""What `sadgs query` and `sadgs export` do: decode relevancy per view, write the maps, select Gaussians."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch

from sadgs.config import PipelineConfig
from sadgs.errors import SadgsError
from sadgs.io import atomic_path, write_figure, write_json
from sadgs.query.cameras import camera_with_long_side
from sadgs.query.extract import check_extract_options, extract_objects, mask_rule
from sadgs.query.field import SemanticField, check_query
from sadgs.query.relevancy import localize, localize_3d, segment
from sadgs.runtime import Runtime


def _write_png(path: Path, pixels: np.ndarray) -> None:
    from PIL import Image

    with atomic_path(path) as tmp:
        Image.fromarray(pixels).save(tmp, format="PNG")


def _write_npy(path: Path, array: np.ndarray) -> None:
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as handle:
            np.save(handle, array)


def heatmap(rel: np.ndarray, low: float = 0.0, high: float = 1.0) -> np.ndarray:
    """uint8 H×W×3 turbo colour map of relevancy, `low`..`high` spanning the whole map."""
    from matplotlib import colormaps

    scaled = np.clip((rel - low) / max(high - low, 1e-6), 0.0, 1.0)
    return (colormaps["turbo"](scaled)[..., :3] * 255).astype(np.uint8)


def outline(mask: np.ndarray, width: int) -> np.ndarray:
    """The pixels of `mask` within `width` pixels of its boundary (bool H×W)."""
    from scipy import ndimage

    if not mask.any():
        return np.zeros_like(mask, dtype=bool)
    inside = ndimage.binary_erosion(mask, iterations=width, border_value=0)
    return mask & ~inside


def mark_pixel(image: np.ndarray, peak: tuple[int, int]) -> np.ndarray:
    """A white cross with a black border at `peak` (row, col), sized to the image."""
    out = image.copy()
    h, w = out.shape[:2]
    arm, thick = max(4, max(h, w) // 40), max(1, max(h, w) // 300)
    row, col = peak
    for colour, pad in (((0, 0, 0), thick + 1), ((255, 255, 255), thick)):
        out[max(0, row - arm - pad + thick) : row + arm + pad - thick + 1, max(0, col - pad) : col + pad + 1] = colour
        out[max(0, row - pad) : row + pad + 1, max(0, col - arm - pad + thick) : col + arm + pad - thick + 1] = colour
    return out


def overlay(image: np.ndarray, mask: np.ndarray, peak: tuple[int, int]) -> np.ndarray:
    """The RGB render with the mask lightly tinted, its outline in yellow, and the most relevant pixel marked."""
    out = image.astype(np.float32).copy()
    out[mask] = 0.75 * out[mask] + 0.25 * np.array([1.0, 0.85, 0.0])
    out = (np.clip(out, 0.0, 1.0) * 255).astype(np.uint8)
    out[outline(mask, max(1, max(mask.shape) // 200))] = (255, 220, 0)
    return mark_pixel(out, peak)


def query_figure(path: Path, text: str, views: Sequence[dict[str, Any]], threshold: float, low: float, high: float) -> None:
    """Per view one row: RGB with the mask outline and best pixel | relevancy with a colour bar | the mask."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    h, w = views[0]["rel"].shape
    panel = 4.2
    fig, axes = plt.subplots(len(views), 3, figsize=(3 * panel + 1.0, len(views) * panel * h / w + 0.6), dpi=130,
                             squeeze=False)
    for row, view in zip(axes, views):
        row[0].imshow(view["overlay"])
        row[0].set_title(f"{view['name']}: RGB, mask outline, best pixel", fontsize=9)
        shown = row[1].imshow(view["rel"], cmap="turbo", vmin=low, vmax=high)
        row[1].contour(view["mask"], levels=[0.5], colors="white", linewidths=0.8)
        row[1].set_title(f"relevancy (max {view['rel'].max():.3f})", fontsize=9)
        bar = fig.colorbar(shown, ax=row[1], fraction=0.046, pad=0.02)
        bar.ax.axhline(threshold, color="white", linewidth=2)
        bar.ax.axhline(threshold, color="black", linewidth=0.8)
        row[2].imshow(view["mask"], cmap="gray", vmin=0, vmax=1)
        row[2].set_title(f"mask r > {threshold:.3f}: {100 * view['mask'].mean():.1f}% of pixels", fontsize=9)
        for ax in row:
            ax.set_xticks([])
            ax.set_yticks([])
    fig.suptitle(f'"{text}"', fontsize=12)
    fig.tight_layout()
    write_figure(path, fig)


def object_figure(path: Path, text: str, renders: Sequence[tuple[str, np.ndarray]], count: int, total: int) -> None:
    """The extracted object alone (its Gaussians only, on white) from a few views, side by side."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    h, w = renders[0][1].shape[:2]
    fig, axes = plt.subplots(1, len(renders), figsize=(4.2 * len(renders), 4.2 * h / w + 0.6), dpi=130, squeeze=False)
    for ax, (name, image) in zip(axes[0], renders):
        ax.imshow(image)
        ax.set_title(name, fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle(f'"{text}" in 3D: {count} of {total} Gaussians, rendered alone', fontsize=12)
    fig.tight_layout()
    write_figure(path, fig)


def render_alone(field: SemanticField, selected: np.ndarray, cameras: Sequence[Any]) -> list[tuple[str, np.ndarray]]:
    """RGB renders (on white) of only the selected Gaussians."""
    from sadgs.render import render_gaussians

    chosen = field.gaussians.subset(torch.from_numpy(selected).to(field.gaussians.means.device))
    out = []
    for camera in cameras:
        trained = next((c for c in field.cameras if c.name == camera.name), camera)
        scale = (camera.width * camera.height / (trained.width * trained.height)) ** 0.5
        with torch.no_grad():
            rgb = render_gaussians(chosen, [camera], background=1.0, backend=field.runtime.backend, pixel_scale=scale).colors[0]
        out.append((camera.name, rgb.clamp(0.0, 1.0).cpu().numpy()))
    return out


def run_query(run_dir: Path, texts: Sequence[str], views: Sequence[str], cfg: PipelineConfig, runtime: Runtime,
              *, verbose: bool = True) -> list[dict[str, Any]]:
    """Per query: relevancy, mask and 2D localization per view (rendered with `query.image_size` pixels on
    the long side), a side-by-side figure, and the 3D localization; returns the summaries it writes to
    `RUN/query/<slug>/query.json`. Every text is checked before anything renders."""
    from tqdm import tqdm

    texts = [check_query(t) for t in texts]
    if not texts:
        raise SadgsError("no query: give one with --queries \"red apple\"")
    if cfg.query.image_size < 16 or cfg.query.figure_views < 1 or cfg.query.object_views < 0:
        raise SadgsError(f"--query.image-size {cfg.query.image_size} / --query.figure-views {cfg.query.figure_views} / "
                         f"--query.object-views {cfg.query.object_views}: need an image size of at least 16 pixels, "
                         "at least one figure view and no negative number of object views")
    field = SemanticField.open(run_dir, cfg, runtime)
    if cfg.query.object_views > 0:
        check_extract_options(field)
    cameras = [camera_with_long_side(c, cfg.query.image_size) for c in field.select_views(views)]
    threshold = field.threshold
    rgb = {camera.name: field.render_rgb(camera) for camera in cameras}
    folded = field.folded(texts)  # every query in one pass: one feature render per view, one extraction pass
    bar = tqdm(cameras, desc=f"query: {len(texts)} relevancy maps", unit="view", disable=len(cameras) < 2 or not verbose)
    all_maps = {camera.name: field.relevancy_maps(camera, folded).cpu().numpy().astype(np.float32) for camera in bar}
    per_gaussian_all = field.gaussian_relevancy(folded)
    extractions = extract_objects(field, folded, progress=verbose) if cfg.query.object_views > 0 else None
    summaries = []
    for index, text in enumerate(texts):
        out_dir = field.run.query_dir(text)
        summary: dict[str, Any] = {
            "query": text, "encoder": field.encoder.name, **field.decoding_summary(),
            "canonical_phrases": list(cfg.decoding.canonical_phrases), "views": {},
        }
        maps = {name: rel[index] for name, rel in all_maps.items()}
        low = float(min(m.min() for m in maps.values()))
        high = float(max(max(m.max() for m in maps.values()), threshold))
        shown = []
        for camera in cameras:
            rel = maps[camera.name]
            peak = localize(rel)
            mask = segment(rel, threshold)
            stem = Path(camera.name).stem
            view_overlay = overlay(rgb[camera.name], mask, peak)
            _write_npy(out_dir / f"{stem}_relevancy.npy", rel)
            _write_png(out_dir / f"{stem}_relevancy.png", mark_pixel(heatmap(rel, low, high), peak))
            _write_png(out_dir / f"{stem}_mask.png", (mask * 255).astype(np.uint8))
            _write_png(out_dir / f"{stem}_overlay.png", view_overlay)
            summary["views"][camera.name] = {
                "size_wh": [camera.width, camera.height],
                "best_pixel_xy": [peak[1], peak[0]], "best_relevancy": round(float(rel[peak]), 4),
                "mask_area_px": int(mask.sum()), "mask_fraction": round(float(mask.mean()), 4),
            }
            if len(shown) < cfg.query.figure_views:
                shown.append({"name": camera.name, "rel": rel, "mask": mask, "overlay": view_overlay})
        summary["colour_range"] = [round(low, 4), round(high, 4)]
        query_figure(out_dir / "figure.png", text, shown, threshold, low, high)
        per_gaussian = per_gaussian_all[index]
        best = int(per_gaussian.argmax())
        summary["gaussian"] = {
            "position": [round(float(v), 5) for v in localize_3d(per_gaussian, field.means())],
            "relevancy": round(float(per_gaussian[best]), 4),
            "selected": int(segment(per_gaussian, threshold).sum()),
            "total": len(field.gaussians),
        }
        if extractions is not None:
            extraction = extractions[index]
            count = int(extraction.selected.sum())
            summary["object"] = {"gaussians": count, "candidates": extraction.candidates, "masks": mask_rule(field),
                                 "figure": "object.png" if count else None}
            if count:
                renders = render_alone(field, extraction.selected, cameras[: cfg.query.object_views])
                object_figure(out_dir / "object.png", text, renders, count, len(field.gaussians))
        write_json(out_dir / "query.json", summary)
        summaries.append(summary)
        if verbose:
            for name, entry in summary["views"].items():
                x, y = entry["best_pixel_xy"]
                print(f"{name}: most relevant pixel (x={x}, y={y}) r={entry['best_relevancy']:.3f}; mask "
                      f"{entry['mask_area_px']} px ({100 * entry['mask_fraction']:.1f}%) above the relevancy threshold {threshold:.3f}")
            g = summary["gaussian"]
            print(f"3D: most relevant Gaussian at {tuple(g['position'])} r={g['relevancy']:.3f}; "
                  f"{g['selected']} of {g['total']} Gaussians above {threshold:.3f}")
            print(f"wrote {out_dir} (side by side: {out_dir / 'figure.png'})")
    return summaries


def export_query(run_dir: Path, texts: Sequence[str], out: Path, cfg: PipelineConfig, runtime: Runtime) -> int:
    """Save the Gaussians that make up each queried object (`sadgs.query.extract`; with several queries,
    their union) as a standard 3DGS PLY; returns how many."""
    from sadgs.gaussians.ply import save_ply
    texts = [check_query(t) for t in texts]
    if not texts:
        raise SadgsError("no query: give one with --queries \"red apple\"")
    if Path(out).suffix.lower() != ".ply":
        raise SadgsError(f"{out}: the export is a PLY file (give a path ending in .ply)")
    field = SemanticField.open(run_dir, cfg, runtime)
    check_extract_options(field)
    rule = mask_rule(field)
    selected = np.zeros(len(field.gaussians), dtype=bool)
    for text, extraction in zip(texts, extract_objects(field, field.folded(texts), progress=True)):
        print(f"{text!r}: {int(extraction.selected.sum())} Gaussians (the connected part of {extraction.candidates} "
              f"with at least {cfg.query.extract_share:g} of their blending weight inside the masks: {rule})")
        selected |= extraction.selected
    count = int(selected.sum())
    if count == 0:
        lower = ("--query.extract-level" if cfg.query.extract_masks == "scene" else "--query.relevancy-threshold")
        raise SadgsError(
            f"no Gaussian puts {cfg.query.extract_share:g} of its blending weight inside the masks of "
            f"{', '.join(map(repr, texts))} ({rule}); lower {lower} or --query.extract-share, or rephrase the query"
        )
    chosen = field.gaussians.subset(torch.from_numpy(selected).to(field.gaussians.means.device))
    save_ply(out, dataclasses.replace(chosen, features=None).to("cpu"))
    print(f"wrote {count} of {len(field.gaussians)} Gaussians to {out}")
    return count
