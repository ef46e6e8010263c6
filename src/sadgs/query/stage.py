"""What `sadgs query` and `sadgs export` do: decode relevancy per view, write the maps, select Gaussians."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from sadgs.config import PipelineConfig
from sadgs.errors import SadgsError
from sadgs.io import atomic_path, write_json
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


def heatmap(rel: np.ndarray) -> np.ndarray:
    """uint8 H×W×3 turbo colour map of relevancy in [0, 1]."""
    from matplotlib import colormaps

    return (colormaps["turbo"](np.clip(rel, 0.0, 1.0))[..., :3] * 255).astype(np.uint8)


def overlay(image: np.ndarray, rel: np.ndarray, peak: tuple[int, int]) -> np.ndarray:
    """The photo tinted by relevancy above 0.5 (the query beats its canonical phrases), a cross at the peak."""
    weight = (np.clip((rel - 0.5) / 0.5, 0.0, 1.0) * 0.7)[..., None]
    out = image * (1.0 - weight) + heatmap(rel).astype(np.float32) / 255.0 * weight
    out = (np.clip(out, 0.0, 1.0) * 255).astype(np.uint8)
    row, col = peak
    h, w = rel.shape
    arm = max(2, min(h, w) // 40)
    out[max(0, row - arm) : row + arm + 1, col] = 255
    out[row, max(0, col - arm) : col + arm + 1] = 255
    return out


def run_query(run_dir: Path, texts: Sequence[str], views: Sequence[str], cfg: PipelineConfig, runtime: Runtime,
              *, verbose: bool = True) -> list[dict[str, Any]]:
    """Per query: relevancy, mask and 2D localization per view, and the 3D localization; returns the summaries
    it writes to `RUN/query/<slug>/query.json`. Every text is checked before anything renders."""
    from tqdm import tqdm

    from sadgs.scene import load_image

    texts = [check_query(t) for t in texts]
    if not texts:
        raise SadgsError("no query: give one with --queries \"red apple\"")
    field = SemanticField.open(run_dir, cfg, runtime)
    cameras = field.select_views(views)
    threshold = cfg.query.relevancy_threshold
    summaries = []
    for text in texts:
        folded = field.folded([text])
        out_dir = field.run.query_dir(text)
        summary: dict[str, Any] = {
            "query": text, "encoder": field.encoder.name, "temperature": cfg.decoding.temperature,
            "relevancy_threshold": threshold, "canonical_phrases": list(cfg.decoding.canonical_phrases), "views": {},
        }
        bar = tqdm(cameras, desc=f"query {text!r}", unit="view", disable=len(cameras) < 2 or not verbose)
        for camera in bar:
            rel = field.relevancy_maps(camera, folded)[0].cpu().numpy().astype(np.float32)
            peak = localize(rel)
            mask = segment(rel, threshold)
            stem = Path(camera.name).stem
            _write_npy(out_dir / f"{stem}_relevancy.npy", rel)
            _write_png(out_dir / f"{stem}_relevancy.png", heatmap(rel))
            _write_png(out_dir / f"{stem}_mask.png", (mask * 255).astype(np.uint8))
            _write_png(out_dir / f"{stem}_overlay.png", overlay(load_image(camera), rel, peak))
            summary["views"][camera.name] = {
                "peak_pixel_xy": [peak[1], peak[0]], "peak_relevancy": round(float(rel[peak]), 4),
                "mask_fraction": round(float(mask.mean()), 4),
            }
            bar.set_postfix(view=camera.name, peak=f"{rel[peak]:.3f}")
        per_gaussian = field.gaussian_relevancy(folded)[0]
        best = int(per_gaussian.argmax())
        summary["gaussian"] = {
            "position": [round(float(v), 5) for v in localize_3d(per_gaussian, field.means())],
            "relevancy": round(float(per_gaussian[best]), 4),
            "selected": int(segment(per_gaussian, threshold).sum()),
            "total": len(field.gaussians),
        }
        write_json(out_dir / "query.json", summary)
        summaries.append(summary)
        if verbose:
            for name, entry in summary["views"].items():
                x, y = entry["peak_pixel_xy"]
                print(f"{name}: most relevant pixel (x={x}, y={y}) r={entry['peak_relevancy']:.3f}; "
                      f"{100 * entry['mask_fraction']:.1f}% of pixels above the relevancy threshold {threshold}")
            g = summary["gaussian"]
            print(f"3D: most relevant Gaussian at {tuple(g['position'])} r={g['relevancy']:.3f}; "
                  f"{g['selected']} of {g['total']} Gaussians above {threshold}")
            print(f"wrote {out_dir}")
    return summaries


def export_query(run_dir: Path, texts: Sequence[str], out: Path, cfg: PipelineConfig, runtime: Runtime) -> int:
    """Save the Gaussians whose relevancy to any of the queries exceeds the threshold as a standard 3DGS PLY;
    returns how many."""
    from sadgs.gaussians.ply import save_ply

    texts = [check_query(t) for t in texts]
    if not texts:
        raise SadgsError("no query: give one with --queries \"red apple\"")
    if Path(out).suffix.lower() != ".ply":
        raise SadgsError(f"{out}: the export is a PLY file (give a path ending in .ply)")
    threshold = cfg.query.relevancy_threshold
    field = SemanticField.open(run_dir, cfg, runtime)
    per_gaussian = field.gaussian_relevancy(field.folded(texts))
    selected = segment(per_gaussian, threshold).any(dim=0)
    count = int(selected.sum())
    if count == 0:
        raise SadgsError(
            f"no Gaussian has relevancy above {threshold} for {', '.join(map(repr, texts))} (highest: "
            f"{float(per_gaussian.max()):.3f}); lower --query.relevancy-threshold or rephrase the query"
        )
    for text, row in zip(texts, per_gaussian):
        print(f"{text!r}: {int(segment(row, threshold).sum())} Gaussians above {threshold}")
    chosen = field.gaussians.subset(selected.to(field.gaussians.means.device))
    save_ply(out, dataclasses.replace(chosen, features=None).to("cpu"))
    print(f"wrote {count} of {len(field.gaussians)} Gaussians to {out}")
    return count
