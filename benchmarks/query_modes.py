"""Query-time relevancy modes on the synthetic specs: canonical vs scene-aware × fixed vs derived calibration.

`train ROOT`: one `sadgs demo` run per (spec, seed) into ROOT/<spec>_s<seed> with `--runtime.threads 1`,
in the order docs/results/query-modes.md's table needs them first (the default spec's seeds, then one seed per new spec,
then the rest); rerunning resumes (complete runs and stages are skipped). `--code DIR` trains with the
sadgs package under DIR/src (e.g. `git archive HEAD src | tar -x -C DIR`), so that edits in a shared
working tree do not reach a training that lasts hours. `score ROOT`: every complete run
scored on its held-out LERF-OVS labels with the four query-time variants on the same trained field; prints
one JSON line per run and a last line with the means over runs.

    .venv/bin/python benchmarks/query_modes.py train /tmp/b18/runs [--only tabletop_s1 ...]
    .venv/bin/python benchmarks/query_modes.py score /tmp/b18/runs
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

SPEC_DIR = Path(__file__).resolve().parents[1] / "src" / "sadgs" / "synthetic"
SPECS = {
    "tabletop": None,
    "desk": SPEC_DIR / "desk.yaml",
    "garden": SPEC_DIR / "garden.yaml",
}
ORDER = [("tabletop", 0), ("tabletop", 1), ("tabletop", 2), ("desk", 0), ("garden", 0),
         ("desk", 1), ("garden", 1), ("desk", 2), ("garden", 2)]
"""The default spec's seeds first, then one seed per new spec, then the rest."""


def run_name(spec: str, seed: int) -> str:
    return f"{spec}_s{seed}"


def is_complete(run: Path) -> bool:
    manifest = run / "manifest.json"
    if not manifest.is_file():
        return False
    stages = json.loads(manifest.read_text()).get("stages", {})
    return all(stages.get(s, {}).get("status") == "complete" for s in ("scene", "geometry", "priors", "semantic"))


def train(root: Path, only: list[str], code: Path | None) -> None:
    env = dict(os.environ)
    if code is not None:
        env["PYTHONPATH"] = str(code.resolve() / "src")
    root.mkdir(parents=True, exist_ok=True)
    for spec, seed in ORDER:
        name = run_name(spec, seed)
        if only and name not in only:
            continue
        out = root / name
        if is_complete(out):
            print(json.dumps({"run": name, "status": "complete"}), flush=True)
            continue
        command = [sys.executable, "-m", "sadgs", "demo", "--out", str(out), "--seed", str(seed),
                   "--runtime.threads", "1"]
        if SPECS[spec] is not None:
            command += ["--spec", str(SPECS[spec])]
        start = time.time()
        with open(root / f"{name}.log", "a") as log:
            code = subprocess.run(command, stdout=log, stderr=subprocess.STDOUT, env=env).returncode
        print(json.dumps({"run": name, "status": "complete" if code == 0 else f"failed ({code})",
                          "seconds": round(time.time() - start, 1)}), flush=True)


VARIANTS = {
    "canonical/fixed": ("canonical", 1.0, 0.6),
    "canonical/derived": ("canonical", None, None),
    "scene/fixed": ("scene", 1.0, 0.6),
    "scene/derived": ("scene", None, None),
}
"""mode, T, mask threshold (None: derived from the run); fixed = the demo preset's T = 1, f_fg = 0.6."""


def similar_pairs(run: Path) -> list[tuple[str, str]]:
    """The spec's look-alike pairs (its identity-switch pairs) as query texts."""
    spec = json.loads((run / "scene" / "synth.json").read_text())["spec"]
    query_of = {o["name"]: o["query"] for o in spec["objects"]}
    return [(query_of[a], query_of[b]) for a, b in spec["tracker"]["id_switch"]["pairs"]]


def score(root: Path, only: list[str]) -> None:
    import dataclasses

    import numpy as np
    import torch

    from sadgs.evaluation.filters import iou
    from sadgs.evaluation.protocols import get_protocol, read_protocol_labels, score_frames
    from sadgs.evaluation.run_eval import frames_to_cameras, render_label_frames
    from sadgs.query.field import SemanticField
    from sadgs.run_folder import RunFolder
    from sadgs.runtime import start_runtime

    torch.set_num_threads(1)
    protocol = get_protocol("lerf-ovs")
    totals: dict[str, dict[str, list[float]]] = {v: {} for v in VARIANTS}
    for spec, seed in ORDER:
        run = root / run_name(spec, seed)
        if only and run.name not in only:
            continue
        if not is_complete(run):
            print(json.dumps({"run": run.name, "status": "not trained"}), flush=True)
            continue
        cfg = RunFolder(run).load_config()
        runtime = start_runtime(dataclasses.replace(cfg.runtime, threads=1))
        field = SemanticField.open(run, cfg, runtime)
        labels = Path(cfg.evaluation.labels)
        frames = read_protocol_labels(protocol, labels)
        pairs = frames_to_cameras(frames, field.cameras, "test", labels)
        rendered = render_label_frames(field, pairs, progress=False)
        line: dict = {"run": run.name, "spec": spec, "seed": seed, "views": len(pairs), "variants": {}}
        for variant, (mode, temperature, threshold) in VARIANTS.items():
            cfg_v = dataclasses.replace(cfg, decoding=dataclasses.replace(cfg.decoding, relevancy=mode, temperature=temperature),
                                        query=dataclasses.replace(cfg.query, relevancy_threshold=threshold))
            field_v = dataclasses.replace(field, cfg=cfg_v, _query_independent=None)
            maps = rendered.decode(field_v, field_v.temperature)
            result = score_frames(protocol, rendered.frames, rendered.maps_for(maps), progress=False)
            per_query = result.per_category()
            index = {c: i for i, c in enumerate(rendered.categories)}
            absolute = [iou(maps[f.name][index[c]] > field_v.threshold, label.mask)
                        for f in rendered.frames for c, label in f.categories.items()]
            pair_loc = {q: per_query[q]["localization_accuracy"] for pair in similar_pairs(run) for q in pair if q in per_query}
            entry = {"miou": result.miou, "loc_acc": result.localization_accuracy, "absolute_mask_miou": float(np.mean(absolute)),
                     "temperature": field_v.temperature, "threshold": field_v.threshold,
                     "pairs_loc": pair_loc, "pairs_loc_views": {q: round(v * per_query[q]["pairs"]) for q, v in pair_loc.items()},
                     "pairs_views": {q: per_query[q]["pairs"] for q in pair_loc},
                     "per_query": {q: {"miou": v["miou"], "loc_acc": v["localization_accuracy"]} for q, v in per_query.items()}}
            line["variants"][variant] = entry
            for key in ("miou", "loc_acc", "absolute_mask_miou"):
                totals[variant].setdefault(key, []).append(entry[key])
            totals[variant].setdefault("pairs_loc_min", []).append(min(pair_loc.values()) if pair_loc else float("nan"))
        print(json.dumps(line), flush=True)
    print(json.dumps({"mean_over_runs": {v: {k: float(np.mean(x)) for k, x in t.items()} for v, t in totals.items() if t},
                      "runs": len(next(iter(totals.values())).get("miou", []))}), flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    p_train = sub.add_parser("train")
    p_train.add_argument("root", type=Path)
    p_train.add_argument("--only", nargs="*", default=[])
    p_train.add_argument("--code", type=Path, default=None, help="train with the sadgs package under CODE/src")
    p_score = sub.add_parser("score")
    p_score.add_argument("root", type=Path)
    p_score.add_argument("--only", nargs="*", default=[])
    args = parser.parse_args()
    if args.command == "train":
        train(args.root, args.only, args.code)
    else:
        score(args.root, args.only)


if __name__ == "__main__":
    main()
