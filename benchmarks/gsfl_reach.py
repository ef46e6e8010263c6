"""What GSFL's Gate 1 can see in a synthetic run, before any training. Prints one JSON line.

Two bounds, from the run's scene (exact ids and depth) and its priors (tracker masks, anchors):

- the geometric factor at the tracker's wrong pixels on objects against its right ones, for both depth terms,
  on the exact depth (sky set to 100 scene units): a wrong pixel a few pixels inside a bleeding band lies
  where |∇D| is zero, so g cannot single it out;
- the anchors' pairwise cosines: a pixel whose feature is exactly its true object's anchor a_t, labelled k by
  the tracker, scores C = (1 + cos(a_t, a_k))/2 · g ≥ (1 + cos(a_t, a_k))/2 · g_min, so for g ≈ 1 Gate 1 can
  make it a candidate only when (1 + cos)/2 < τ_conf; the share of anchor pairs where that is possible at
  τ_conf's start and end values, and the same over the (true, tracker) pairs of the actual wrong pixels.

    PYTHONPATH=src python benchmarks/gsfl_reach.py RUN
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from sadgs.config import GSFLConfig
from sadgs.priors.anchors import load_anchors
from sadgs.priors.formats import read_track_mask
from sadgs.run_folder import RunFolder
from sadgs.semantic.gates import depth_edge
from sadgs.semantic.truth import read_track_instances

SKY_DEPTH = 100.0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path)
    args = parser.parse_args()
    run = RunFolder(args.run)
    scene = run.data_path()
    cfg = GSFLConfig()
    owner = read_track_instances(scene / "ground_truth" / "tracks.json")
    lut = np.zeros(256, np.int64)
    for track, obj in owner.items():
        lut[track] = obj
    anchors = load_anchors(run.root / "priors")
    vectors = np.asarray(anchors.vectors, dtype=np.float64)
    vectors /= np.linalg.norm(vectors, axis=1, keepdims=True)
    track_ids = [int(i) for i in anchors.ids]
    cos = vectors @ vectors.T
    object_anchor = {}
    for row, track in enumerate(track_ids):
        object_anchor.setdefault(owner.get(track, -1), row)  # the object's first-seen track's anchor

    factors = {"wrong": {"absolute": [], "relative": []}, "right": {"absolute": [], "relative": []}}
    pair_cos = []
    for mask_path in sorted((run.root / "priors" / "masks").glob("*.png")):
        mask = read_track_mask(mask_path).astype(np.int64)
        ids = read_track_mask(scene / "ground_truth" / "ids" / mask_path.name).astype(np.int64)
        depth = np.load(scene / "ground_truth" / "depth" / f"{mask_path.stem}.npy").astype(np.float64)
        depth[~np.isfinite(depth)] = SKY_DEPTH
        on_object = (mask > 0) & (ids > 0)
        wrong = on_object & (lut[mask] != ids)
        edges = {term: depth_edge(torch.from_numpy(depth), term).numpy() for term in ("absolute", "relative")}
        for term, lam in (("absolute", cfg.depth_lambda), ("relative", cfg.relative_depth_lambda)):
            factors["wrong"][term].append(np.exp(-lam * edges[term][wrong]))
            factors["right"][term].append(np.exp(-lam * edges[term][on_object & ~wrong]))
        row_of = {t: r for r, t in enumerate(track_ids)}
        for t, k in zip(ids[wrong], mask[wrong]):
            if int(k) in row_of and int(t) in object_anchor:
                pair_cos.append(cos[object_anchor[int(t)], row_of[int(k)]])
    result: dict = {"run": str(run.root), "tau_conf": [cfg.tau_conf_start, cfg.tau_conf_end]}
    for kind in ("wrong", "right"):
        for term in ("absolute", "relative"):
            g = np.concatenate(factors[kind][term])
            result[f"{kind}_pixels"] = int(g.size)
            result[f"{kind}_{term}_share_factor_below"] = {str(t): float((g < t).mean()) for t in (0.99, 0.9)}
    upper = cos[np.triu_indices(len(vectors), 1)]
    result["anchor_pair_cos"] = {q: float(np.percentile(upper, p)) for q, p in (("min", 0), ("median", 50), ("max", 100))}
    for name, values in (("anchor_pairs", upper), ("wrong_pixel_pairs", np.asarray(pair_cos))):
        if values.size:
            result[f"{name}_gate1_possible"] = {str(tau): float(((1 + values) / 2 < tau).mean())
                                                for tau in (cfg.tau_conf_start, cfg.tau_conf_end)}
            result[f"{name}_median_cos"] = float(np.median(values))
    print(json.dumps(result))


if __name__ == "__main__":
    main()
