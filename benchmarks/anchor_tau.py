"""How well does τ separate paraphrases from outliers in a text encoder's space? Prints JSON.

Each object gets 10 VLM-style descriptions, 40 random draws per object: 8 paraphrases / attribute variants
of its name and 2 outliers (20%): a neighbouring object's name (a leaked mask) and a background word (a
bad crop). For each τ we report the fraction of paraphrases kept and of outliers dropped under the paper's
rule cos(z, mean(z)) > τ (the mean includes the outliers, as in the paper), and how often an object would
lose all its descriptions (the fallback).

    PYTHONPATH=src python benchmarks/anchor_tau.py [--encoder minilm] [--descriptions RUN/priors/descriptions.json]

With `--descriptions`, the objects and their descriptions are yours (a descriptions.json as `sadgs priors`
writes it: track id → [{"view", "text"}]): each draw adds one of another track's descriptions and one
background word to a track's own, and the sweep also reports the share of your descriptions each τ keeps
as they are. Pick τ where the outliers are dropped and your descriptions kept, for the encoder you run.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from sadgs.config import TextEncoderConfig
from sadgs.priors.formats import read_descriptions
from sadgs.priors.text_encoders import get_text_encoder

# object → paraphrases a VLM gives for crops of it from different views
PARAPHRASES = {
    "red apple": ["red apple", "a red apple", "apple", "shiny red apple", "red fruit", "ripe apple", "an apple", "small red apple"],
    "coffee mug": ["coffee mug", "white mug", "ceramic mug", "a coffee cup", "mug", "white coffee mug", "cup", "porcelain mug"],
    "rubber duck": ["rubber duck", "yellow rubber duck", "toy duck", "rubber ducky", "a yellow duck toy", "duck toy", "bath duck", "small rubber duck"],
    "chopsticks": ["chopsticks", "wooden chopsticks", "pair of chopsticks", "chopstick", "bamboo chopsticks", "two chopsticks", "eating sticks", "black chopsticks"],
    "toaster": ["toaster", "silver toaster", "electric toaster", "a toaster", "chrome toaster", "kitchen toaster", "two-slot toaster", "bread toaster"],
    "stuffed bear": ["stuffed bear", "teddy bear", "plush bear", "brown teddy bear", "stuffed animal", "soft toy bear", "a teddy", "bear plush toy"],
    "glass of water": ["glass of water", "water glass", "clear glass", "drinking glass", "a glass", "tumbler of water", "glass cup", "transparent glass"],
    "green toy chair": ["green toy chair", "small green chair", "toy chair", "green chair", "miniature chair", "doll chair", "plastic green chair", "little chair"],
}
BACKGROUND = ["table", "wall", "floor", "wooden surface", "background", "shadow", "countertop", "white wall"]


def draw(objects: dict[str, list[str]], rng: np.random.Generator, resample: bool) -> tuple[list[str], list[str]]:
    """One draw per object: its descriptions (8 resampled paraphrases, or all of yours), then a neighbour's name
    (built-in) or description (yours) and a background word."""
    names = list(objects)
    draws = []
    for obj in names:
        own = list(rng.choice(objects[obj], size=8, replace=True)) if resample else list(objects[obj])
        other = str(rng.choice([o for o in names if o != obj]))
        neighbour = other if resample else str(rng.choice(objects[other]))  # built-in: the neighbour's name
        draws.append((own, [neighbour, str(rng.choice(BACKGROUND))]))
    return draws


def cos_to_mean(table: dict[str, np.ndarray], texts: list[str]) -> np.ndarray:
    z = np.stack([table[t] for t in texts])
    mean = z.mean(0)
    return z @ (mean / np.linalg.norm(mean))


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--encoder", default="minilm")
    parser.add_argument("--descriptions", type=Path, default=None,
                        help="your descriptions.json (RUN/priors/descriptions.json) instead of the built-in objects")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    if args.descriptions is not None:
        objects = {str(k): sorted({d["text"] for d in v}) for k, v in read_descriptions(args.descriptions).items()}
        objects = {k: v for k, v in objects.items() if v}
        if len(objects) < 2:
            raise SystemExit(f"{args.descriptions}: needs descriptions of at least 2 tracks (one is the other's neighbour)")
    else:
        objects = PARAPHRASES
    encoder = get_text_encoder(TextEncoderConfig(name=args.encoder), None)
    texts = sorted({t for v in objects.values() for t in v} | set(BACKGROUND))
    table = dict(zip(texts, encoder.encode(texts)))
    rng = np.random.default_rng(args.seed)
    taus = [round(x, 2) for x in np.arange(0.50, 0.951, 0.05)]
    inlier_cos, neighbour_cos, background_cos = [], [], []
    trials = []
    for _ in range(40):
        for own, outliers in draw(objects, rng, resample=args.descriptions is None):
            cos = cos_to_mean(table, own + outliers)
            inlier_cos += cos[: len(own)].tolist()
            neighbour_cos.append(float(cos[len(own)]))
            background_cos.append(float(cos[len(own) + 1]))
            trials.append(cos)
    as_given = np.concatenate([cos_to_mean(table, v) for v in objects.values()])
    inl, nb, bg = map(np.asarray, (inlier_cos, neighbour_cos, background_cos))
    sweep = []
    for tau in taus:
        fallback = float(np.mean([not (c > tau).any() for c in trials]))
        row = {"tau": tau, "paraphrases_kept": round(float((inl > tau).mean()), 3),
               "neighbours_dropped": round(float((nb <= tau).mean()), 3),
               "background_dropped": round(float((bg <= tau).mean()), 3), "fallback_rate": round(fallback, 3)}
        if args.descriptions is not None:
            row["your_descriptions_kept_as_given"] = round(float((as_given > tau).mean()), 3)
        sweep.append(row)
    pct = lambda a: {p: round(float(np.percentile(a, p)), 3) for p in (5, 25, 50, 75, 95)}
    print(json.dumps({"encoder": encoder.name, "objects": "built-in" if args.descriptions is None else str(args.descriptions),
                      "outliers_per_draw": 2,
                      "cos_to_mean_percentiles": {"paraphrase": pct(inl), "neighbour": pct(nb), "background": pct(bg)},
                      "sweep": sweep}, indent=1))


if __name__ == "__main__":
    main()
