"""Where a look-alike query is decided: the text encoder's ranking of the scene's anchors.

For every member of a spec's similar pairs (its identity-switch pairs), in each trained run given: the cosine of
the query's embedding to the anchor(s) of its own object (the tracks whose descriptions mostly came from it, by
the generator's ground truth in scene/noise_report.json) and to the best anchor of any other object, and what the
scene-aware rule makes of them (`query.relevancy.scene_negatives` at the run's κ):

- `separable`: its own anchor is first and the other object's anchor is a negative (below s* − κσ);
- `within margin`: its own anchor is first, but the other one is within κσ, so both are named and lit;
- `encoder ranks another first`: another object's anchor is closer to the query than its own.

No rule that reads only the query's embedding and the anchors can make the last case localise the right object.
Prints one JSON line per run and a last line with the counts over runs.

    .venv/bin/python benchmarks/query_anchor_ranks.py /tmp/b18/runs/*_s[0-9]
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import Counter
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from query_modes import similar_pairs  # noqa: E402


def anchor_objects(run: Path) -> dict[int, int]:
    """Track id → the object (index into the spec's objects) that most of its descriptions came from."""
    truth = json.loads((run / "scene" / "noise_report.json").read_text())["descriptions"]["truth"]
    votes: dict[int, Counter] = {}
    for entry in truth:
        votes.setdefault(int(entry["track"]), Counter())[int(entry["object_id"]) - 1] += 1
    return {track: counts.most_common(1)[0][0] for track, counts in votes.items()}


def ranks(run: Path) -> dict:
    import numpy as np

    from sadgs.priors.anchors import load_anchors
    from sadgs.priors.text_encoders import get_text_encoder
    from sadgs.query.relevancy import anchor_similarity_stats, scene_negatives
    from sadgs.run_folder import RunFolder

    cfg = RunFolder(run).load_config()
    anchors = load_anchors(run / "priors")
    encoder = get_text_encoder(cfg.text_encoder, run / "cache" / "text")
    spec = json.loads((run / "scene" / "synth.json").read_text())["spec"]
    index_of = {o["query"]: i for i, o in enumerate(spec["objects"])}
    owner = anchor_objects(run)
    vectors = np.asarray(anchors.vectors, np.float64)
    vectors /= np.linalg.norm(vectors, axis=1, keepdims=True)
    _, sigma = anchor_similarity_stats(vectors)
    kappa = cfg.decoding.negative_margin
    queries = [q for pair in similar_pairs(run) for q in pair]
    embedded = np.asarray(encoder.encode(queries), np.float64)
    embedded /= np.linalg.norm(embedded, axis=1, keepdims=True)
    negatives = scene_negatives(embedded, vectors, kappa)
    out = {}
    for row, query in enumerate(queries):
        sims = embedded[row] @ vectors.T
        own = [k for k, track in enumerate(anchors.ids) if owner.get(int(track)) == index_of[query]]
        other = [k for k in range(len(anchors.ids)) if k not in own]
        best_own = max(own, key=lambda k: sims[k]) if own else None
        best_other = max(other, key=lambda k: sims[k])
        if best_own is None or sims[best_other] > sims[best_own]:
            verdict = "encoder ranks another first"
        elif negatives[row, best_other]:
            verdict = "separable"
        else:
            verdict = "within margin"
        out[query] = {"own": anchors.names[best_own] if best_own is not None else None,
                      "own_cos": round(float(sims[best_own]), 4) if best_own is not None else None,
                      "other": anchors.names[best_other], "other_cos": round(float(sims[best_other]), 4),
                      "kappa_sigma": round(kappa * sigma, 4), "verdict": verdict}
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path)
    args = parser.parse_args()
    totals: Counter = Counter()
    for run in args.runs:
        result = ranks(run)
        totals.update(r["verdict"] for r in result.values())
        print(json.dumps({"run": run.name, "queries": result}), flush=True)
    print(json.dumps({"runs": len(args.runs), "verdicts": dict(totals)}))


if __name__ == "__main__":
    main()
