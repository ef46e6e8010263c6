"""3D extraction against the synthetic scene's analytic object volumes: opacity-weighted precision and recall
per object, for `sadgs export`'s selection (`sadgs.query.extract`) and for the per-Gaussian threshold it
replaced (every Gaussian whose own relevancy passes). One JSON line per (run, decoding, object), then one
line of means.

A Gaussian lies in an object when its centre is within `--tolerance` metres of one of the object's parts
(the parts' implicit functions are signed distances or, for ellipsoids, bounded by them). Precision = the
opacity of the selected Gaussians inside the object / the opacity selected; recall = the opacity of the
selected Gaussians inside / the opacity of all Gaussians inside (at least `query.min_opacity` opaque).

    .venv/bin/python benchmarks/extraction.py /tmp/b18/runs/tabletop_s0 [--decoding canonical/fixed scene/derived]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np
import torch

DECODINGS = {"canonical/fixed": ("canonical", 1.0, 0.6), "scene/derived": ("scene", None, None)}
"""mode, T, mask threshold (None: derived from the run)."""


def inside_objects(run: Path, means: np.ndarray, tolerance: float) -> dict[str, np.ndarray]:
    """Query text → (N,) bool: the Gaussian centres within `tolerance` of the object's analytic volume."""
    from sadgs.synthetic.geometry import build_primitives
    from sadgs.synthetic.spec import spec_from_dict

    spec = spec_from_dict(json.loads((run / "scene" / "synth.json").read_text())["spec"])
    inside: dict[str, np.ndarray] = {}
    for prim in build_primitives(spec):
        if prim.object_id == 0:
            continue
        query = spec.objects[prim.object_id - 1].query
        hit = prim.implicit(prim.to_local(means)) < tolerance
        inside[query] = inside.get(query, np.zeros(len(means), dtype=bool)) | hit
    return inside


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", type=Path, nargs="+")
    parser.add_argument("--decoding", nargs="*", default=list(DECODINGS), choices=list(DECODINGS))
    parser.add_argument("--tolerance", type=float, default=0.005)
    args = parser.parse_args()
    torch.set_num_threads(1)

    from sadgs.query.extract import extract_object
    from sadgs.query.field import SemanticField
    from sadgs.query.relevancy import segment
    from sadgs.runs import RunFolder
    from sadgs.runtime import start_runtime

    rows = []
    for run in args.runs:
        cfg = RunFolder(run).load_config()
        runtime = start_runtime(dataclasses.replace(cfg.runtime, threads=1))
        base = SemanticField.open(run, cfg, runtime)
        means = base.means()
        opacity = base.gaussians.opacities.detach().cpu().numpy().astype(np.float64)
        opaque = opacity >= cfg.query.min_opacity
        objects = inside_objects(run, means, args.tolerance)
        for name in args.decoding:
            mode, temperature, threshold = DECODINGS[name]
            cfg_v = dataclasses.replace(cfg, decoding=dataclasses.replace(cfg.decoding, relevancy=mode, temperature=temperature),
                                        query=dataclasses.replace(cfg.query, relevancy_threshold=threshold))
            field = dataclasses.replace(base, cfg=cfg_v, _query_independent=None)
            for query, inside in objects.items():
                start = time.perf_counter()
                folded = field.folded([query])
                extracted = extract_object(field, folded).selected
                seconds = time.perf_counter() - start
                thresholded = segment(field.gaussian_relevancy(folded)[0], field.threshold).cpu().numpy() & opaque
                truth = float(opacity[inside & opaque].sum())
                row = {"run": run.name, "decoding": name, "query": query, "gaussians_inside": int((inside & opaque).sum()),
                       "seconds": round(seconds, 2)}
                for rule, chosen in (("extract", extracted), ("threshold", thresholded)):
                    picked = float(opacity[chosen].sum())
                    hit = float(opacity[chosen & inside].sum())
                    row[rule] = {"gaussians": int(chosen.sum()), "precision": hit / picked if picked else None,
                                 "recall": hit / truth if truth else None}
                rows.append(row)
                print(json.dumps(row), flush=True)
    summary = {}
    for name in args.decoding:
        for rule in ("extract", "threshold"):
            mine = [r[rule] for r in rows if r["decoding"] == name]
            precision = [m["precision"] for m in mine if m["precision"] is not None]
            recall = [m["recall"] for m in mine if m["recall"] is not None]
            goal = sum(1 for m in mine if (m["precision"] or 0) >= 0.9 and (m["recall"] or 0) >= 0.8)
            summary[f"{name}/{rule}"] = {"mean_precision": float(np.mean(precision)) if precision else None,
                                         "mean_recall": float(np.mean(recall)) if recall else None,
                                         "objects_meeting_goal": goal, "objects": len(mine)}
    print(json.dumps({"means": summary}), flush=True)


if __name__ == "__main__":
    main()
