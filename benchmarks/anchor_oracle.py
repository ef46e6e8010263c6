"""The best LERF-OVS mIoU a semantic field could reach with a run's anchors and text encoder. Prints JSON.

Every labelled pixel gets its object's anchor exactly (the normalised sum of the anchors of the object's
tracks, from the synthetic scene's `ground_truth/tracks.json`), every other pixel the background target, and
the maps are decoded with the paper's relevancy and scored by `sadgs.evaluation.protocols`. What such a
perfect field still loses is the text space's own limit: on the demo scene this showed that "red mug" vs
"blue mug" fails for any field, and it picked the `demo` preset's background target
(`SemanticConfig.background_phrases`).

    PYTHONPATH=src python benchmarks/anchor_oracle.py RUN [--frames train] [--temperatures 1.0]
        [--backgrounds canonical-mean background "the floor"]

RUN is a run of a `sadgs synth` scene whose priors stage is complete (e.g. `sadgs demo --out RUN`). The maps
are decoded against the run's recorded canonical phrases, at its recorded temperature unless --temperatures
says otherwise.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import get_args

import numpy as np

CANONICAL_MEAN = "canonical-mean"


def main() -> None:
    from sadgs.config import TextEncoderConfig
    from sadgs.errors import input_error
    from sadgs.evaluation.protocols import get_protocol, read_protocol_labels, score_frames
    from sadgs.config import ProtocolName
    from sadgs.evaluation.run_eval import frames_to_cameras
    from sadgs.io import read_json
    from sadgs.priors.anchors import load_anchors, unit_vector
    from sadgs.priors.text_encoders import get_text_encoder
    from sadgs.query.relevancy import relevancy
    from sadgs.run_folder import RunFolder, text_cache_dir
    from sadgs.scene import load_scene
    from sadgs.semantic.data import background_target

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run", type=Path)
    parser.add_argument("--frames", choices=("all", "train", "test"), default="train")
    parser.add_argument("--temperatures", type=float, nargs="+", default=None,
                        help="decoding temperatures T (default: the run's recorded --decoding.temperature)")
    parser.add_argument("--backgrounds", nargs="+", default=[CANONICAL_MEAN, "background"],
                        help=f"background targets: phrases, or {CANONICAL_MEAN!r} for the canonical phrases' mean")
    parser.add_argument("--protocol", default="lerf-ovs", choices=get_args(ProtocolName))
    args = parser.parse_args()

    run = RunFolder(args.run)
    cfg = run.load_config()
    temperatures = args.temperatures or [cfg.decoding.temperature]
    data = run.data_path()
    anchors = load_anchors(run.root / "priors")
    tracks_path = data / "ground_truth" / "tracks.json"
    if not tracks_path.is_file():
        raise SystemExit(input_error(tracks_path, "no ground-truth tracks", "the oracle needs a `sadgs synth` scene"))
    track_row = {track: row for row, track in enumerate(anchors.ids)}
    anchor_of = {}
    for obj in read_json(tracks_path)["objects"]:
        rows = [track_row[t] for t in obj["tracks"] if t in track_row]
        if rows:
            anchor_of[obj["query"]] = unit_vector(anchors.vectors[rows].sum(axis=0))

    protocol = get_protocol(args.protocol)
    label_dir = next((data / "label").iterdir())
    frames = [f for f, _ in frames_to_cameras(read_protocol_labels(protocol, label_dir), load_scene(data, cfg.data).cameras,
                                              args.frames, label_dir)]
    categories = sorted({c for f in frames for c in f.categories})
    encoder = get_text_encoder(TextEncoderConfig(name=anchors.encoder), text_cache_dir(run.root))
    canonical_phrases = list(cfg.decoding.canonical_phrases)
    embedded = encoder.encode(categories + canonical_phrases)
    queries, canonical = embedded[: len(categories)], embedded[len(categories) :]

    # The maps are piecewise constant: decode each distinct feature once and paint it by an index map.
    painted = list(anchor_of)
    index_maps = {}
    for frame in frames:
        index = np.zeros((frame.height, frame.width), np.int64)  # 0: background target
        for category, label in frame.categories.items():
            if category in anchor_of:
                index[label.mask] = 1 + painted.index(category)
        index_maps[frame.name] = index
    for background in args.backgrounds:
        target = background_target(encoder, canonical_phrases if background == CANONICAL_MEAN else [background])
        table = np.stack([target] + [anchor_of[c] for c in painted])
        for temperature in temperatures:
            decoded = {c: relevancy(table, q, canonical, temperature) for c, q in zip(categories, queries)}
            maps = {f.name: {c: decoded[c][index_maps[f.name]] for c in categories} for f in frames}
            result = score_frames(protocol, frames, lambda f, c: maps[f.name][c], progress=False)
            print(json.dumps({
                "background": background, "temperature": temperature, "frames": args.frames, "protocol": protocol.name,
                "miou": round(100 * result.miou, 2),
                "per_query": {c: round(100 * v["miou"], 1) for c, v in result.per_category().items()},
            }), flush=True)


if __name__ == "__main__":
    main()
