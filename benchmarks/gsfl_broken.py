"""Which objects GSFL's relabelling fixes and breaks in a finished synthetic `lift` run, by true object. Prints JSON.

The run's last GSFL round is replayed on every training view with the run's final field and τ_conf: each right
tracker pixel that the gates give to another object (or to background) counts as broken, by (true object →
refined object); each wrong one they give its true object counts as fixed. Needs the scene's ground truth
(`sadgs synth`, or a `sadgs bench synthetic` cell).

    PYTHONPATH=src python benchmarks/gsfl_broken.py RUN [--most 10]
"""

from __future__ import annotations

import argparse
import json
from collections import Counter
from pathlib import Path

import numpy as np

from sadgs.io import read_json
from sadgs.run_folder import RunFolder
from sadgs.runtime import start_runtime
from sadgs.semantic.data import SemanticData
from sadgs.semantic.lift import LiftState, lift_vectors, read_lift, round_tau


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path)
    parser.add_argument("--most", type=int, default=10, help="rows of each list")
    args = parser.parse_args()
    run = RunFolder(args.run)
    cfg = run.load_config()
    if cfg.semantic.method != "lift" or not cfg.semantic.gsfl.enabled:
        raise SystemExit(f"gsfl_broken: {run.root} is not a lift run with GSFL (method {cfg.semantic.method})")
    data = SemanticData(run, cfg, start_runtime(cfg.runtime))
    if data.instance_of_label is None:
        raise SystemExit(f"gsfl_broken: {run.data_path()} has no ground truth")
    state = LiftState(data, cfg.semantic, lift_vectors(data))
    state.pi = read_lift(run.root / "semantic", len(data.gaussians), state.vectors.shape[0]).to(data.device)
    objects = read_json(run.data_path() / "ground_truth" / "tracks.json")["objects"]
    name = {0: "background", **{int(o["object_id"]): o["name"] for o in objects}}
    instance = np.append(data.instance_of_label, 0)
    tau = round_tau(cfg.semantic, cfg.semantic.gsfl.rounds)
    broken: Counter = Counter()
    fixed: Counter = Counter()
    right = 0
    for view in data.views:
        labels, _, _ = state.relabel(view, tau)
        tracker, refined, true = instance[view.labels.cpu().numpy()], instance[labels.cpu().numpy()], view.true_ids
        ok = tracker == true
        right += int(ok.sum())
        broken.update(zip(true[ok & (refined != true)].tolist(), refined[ok & (refined != true)].tolist()))
        fixed.update(true[~ok & (refined == true)].tolist())
    print(json.dumps({
        "run": str(run.root), "gates": cfg.semantic.gsfl.gates, "tau_conf": tau, "right_pixels": right,
        "broken": [{"true": name[a], "refined": name[b], "pixels": n} for (a, b), n in broken.most_common(args.most)],
        "fixed": [{"object": name[a], "pixels": n} for a, n in fixed.most_common(args.most)],
    }))


if __name__ == "__main__":
    main()
