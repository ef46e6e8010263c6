"""3D extraction against the synthetic scene's analytic object volumes: opacity-weighted precision and recall
per object, for `sadgs export`'s selection (`sadgs.query.extract`) and for the per-Gaussian threshold it
replaced (every Gaussian whose own relevancy passes). One JSON line per (run, decoding, object), then one
line of means.

Two ground truths, both scored in one run:
- `centre`: a Gaussian lies in an object when its centre is within `--tolerance` metres of one of the
  object's parts (the parts' implicit functions are signed distances or, for ellipsoids, bounded by them).
- `footprint`: a Gaussian belongs to the primitive (an object's part or the table) whose surface is nearest
  its centre, when its footprint reaches that surface: the distance is under `--tolerance` or under two of
  its largest standard deviations. It counts the Gaussians that 3DGS floats a little off a textureless
  surface (the plate's white top, the book's plain cover) as what they render, and a Gaussian between the
  object and the table as whichever surface it is nearer.
Precision = the opacity of the selected Gaussians in the object / the opacity selected; recall = the opacity
of the selected Gaussians in the object / the opacity of all Gaussians in it (at least `query.min_opacity`
opaque). `--masks` picks the 2D masks the extraction counts weight inside (`query.extract_masks`: `scene`, the
relevancy above `query.extract_level` of its range over the training views; `threshold`, relevancy above
the decoding's mask threshold); each rule is a column. `--shares` scores the extraction at several `--query.extract-share` values on the same blending
weights (one set of renders per query); each row then has `extract@<share>` entries.

    .venv/bin/python benchmarks/extraction.py /tmp/b18/runs/tabletop_s0 [--decoding canonical/fixed scene/derived]
        [--masks scene threshold] [--shares 0.5 0.6 0.7 0.8 0.9]
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import time
from pathlib import Path

import numpy as np
import torch

DECODINGS = {"canonical/fixed": ("canonical", 1.0, 0.6), "scene/derived": ("scene", None, None)}
"""mode, T, mask threshold (None: derived from the run)."""


def inside_objects(run: Path, means: np.ndarray, sigmas: np.ndarray, tolerance: float
                   ) -> dict[str, dict[str, np.ndarray]]:
    """Truth name → query text → (N,) bool: the Gaussians in the object (the module docstring's two truths);
    `sigmas` (N,) are the Gaussians' largest standard deviations."""
    from sadgs.synthetic.geometry import build_primitives
    from sadgs.synthetic.spec import spec_from_dict

    spec = spec_from_dict(json.loads((run / "scene" / "synth.json").read_text())["spec"])
    primitives = build_primitives(spec)
    distance = np.stack([np.maximum(prim.implicit(prim.to_local(means)), 0.0) for prim in primitives])  # (P, N)
    nearest = distance.argmin(axis=0)
    reaches = distance.min(axis=0) < np.maximum(tolerance, 2.0 * sigmas)
    truths: dict[str, dict[str, np.ndarray]] = {"centre": {}, "footprint": {}}
    for index, prim in enumerate(primitives):
        if prim.object_id == 0:
            continue
        query = spec.objects[prim.object_id - 1].query
        empty = np.zeros(len(means), dtype=bool)
        truths["centre"][query] = truths["centre"].get(query, empty) | (distance[index] < tolerance)
        truths["footprint"][query] = truths["footprint"].get(query, empty) | ((nearest == index) & reaches)
    return truths


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", type=Path, nargs="+")
    parser.add_argument("--decoding", nargs="*", default=list(DECODINGS), choices=list(DECODINGS))
    parser.add_argument("--tolerance", type=float, default=0.005)
    parser.add_argument("--masks", nargs="*", default=["scene", "threshold"], choices=["scene", "threshold"])
    parser.add_argument("--shares", type=float, nargs="*", default=None,
                        help="extract-share values to score (default: each run's configured value)")
    args = parser.parse_args()
    torch.set_num_threads(1)

    from sadgs.query.extract import mask_weights, select_object
    from sadgs.query.field import SemanticField
    from sadgs.query.relevancy import segment
    from sadgs.run_folder import RunFolder
    from sadgs.runtime import start_runtime

    rows = []
    for run in args.runs:
        cfg = RunFolder(run).load_config()
        runtime = start_runtime(dataclasses.replace(cfg.runtime, threads=1))
        base = SemanticField.open(run, cfg, runtime)
        means = base.means()
        opacity = base.gaussians.opacities.detach().cpu().numpy().astype(np.float64)
        opaque = opacity >= cfg.query.min_opacity
        sigmas = base.gaussians.log_scales.detach().exp().max(dim=1).values.cpu().numpy().astype(np.float64)
        truths = inside_objects(run, means, sigmas, args.tolerance)
        for name in args.decoding:
            mode, temperature, threshold = DECODINGS[name]
            cfg_v = dataclasses.replace(cfg, decoding=dataclasses.replace(cfg.decoding, relevancy=mode, temperature=temperature),
                                        query=dataclasses.replace(cfg.query, relevancy_threshold=threshold))
            field = dataclasses.replace(base, cfg=cfg_v, _query_independent=None)
            for query in truths["centre"]:
                start = time.perf_counter()
                folded = field.folded([query])
                rules = {}
                for masks in args.masks:
                    inside_w, seen_w = mask_weights(field, folded, None if masks == "scene" else field.threshold)
                    for share in args.shares or [cfg.query.extract_share]:
                        share_cfg = dataclasses.replace(cfg_v, query=dataclasses.replace(cfg_v.query, extract_share=share))
                        chosen = select_object(dataclasses.replace(field, cfg=share_cfg), inside_w[0], seen_w).selected
                        rules[f"extract/{masks}@{share:g}" if args.shares else f"extract/{masks}"] = chosen
                seconds = time.perf_counter() - start
                rules["threshold"] = segment(field.gaussian_relevancy(folded)[0], field.threshold).cpu().numpy() & opaque
                row = {"run": run.name, "decoding": name, "query": query, "seconds": round(seconds, 2)}
                for truth_name, objects in truths.items():
                    inside = objects[query]
                    truth = float(opacity[inside & opaque].sum())
                    scores: dict[str, object] = {"gaussians_inside": int((inside & opaque).sum())}
                    for rule, chosen in rules.items():
                        picked = float(opacity[chosen].sum())
                        hit = float(opacity[chosen & inside].sum())
                        scores[rule] = {"gaussians": int(chosen.sum()), "precision": hit / picked if picked else None,
                                        "recall": hit / truth if truth else None}
                    row[truth_name] = scores
                rows.append(row)
                print(json.dumps(row), flush=True)
    summary = {}
    rule_names = [k for k in rows[0]["centre"] if k != "gaussians_inside"] if rows else []
    for name, truth_name, rule in itertools.product(args.decoding, ("centre", "footprint"), rule_names):
        mine = [r[truth_name][rule] for r in rows if r["decoding"] == name]
        precision = [m["precision"] for m in mine if m["precision"] is not None]
        recall = [m["recall"] for m in mine if m["recall"] is not None]
        goal = sum(1 for m in mine if (m["precision"] or 0) >= 0.9 and (m["recall"] or 0) >= 0.8)
        summary[f"{name}/{truth_name}/{rule}"] = {"mean_precision": float(np.mean(precision)) if precision else None,
                                                  "mean_recall": float(np.mean(recall)) if recall else None,
                                                  "objects_meeting_goal": goal, "objects": len(mine)}
    print(json.dumps({"means": summary}), flush=True)


if __name__ == "__main__":
    main()
