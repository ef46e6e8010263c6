"""How well does τ separate paraphrases from outliers in a text encoder's space? Prints JSON.

Each object gets 10 VLM-style descriptions, 40 random draws per object: 8 paraphrases / attribute variants
of its name and 2 outliers (20%): a neighbouring object's name (a leaked mask) and a background word (a
bad crop). For each τ we report the fraction of paraphrases kept and of outliers dropped under the paper's
rule cos(z, mean(z)) > τ (the mean includes the outliers, as in the paper), and how often an object would
lose all its descriptions (the fallback).

    PYTHONPATH=src python benchmarks/anchor_tau.py [--encoder minilm]
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from sadgs.config import TextEncoderConfig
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


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--encoder", default="minilm")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    encoder = get_text_encoder(TextEncoderConfig(name=args.encoder), None)
    names = list(PARAPHRASES)
    texts = sorted({t for v in PARAPHRASES.values() for t in v} | set(BACKGROUND))
    table = dict(zip(texts, encoder.encode(texts)))
    rng = np.random.default_rng(args.seed)
    taus = [round(x, 2) for x in np.arange(0.50, 0.951, 0.05)]
    inlier_cos, neighbour_cos, background_cos = [], [], []
    trials = []
    for trial in range(40):
        for obj in names:
            n = 10
            inliers = list(rng.choice(PARAPHRASES[obj], size=n - 2, replace=True))
            neighbour = rng.choice([o for o in names if o != obj])
            outliers = [("neighbour", str(neighbour)), ("background", str(rng.choice(BACKGROUND)))]
            z = np.stack([table[t] for t in inliers] + [table[t] for _, t in outliers])
            mean = z.mean(0)
            cos = z @ (mean / np.linalg.norm(mean))
            inlier_cos += cos[: n - 2].tolist()
            neighbour_cos.append(float(cos[n - 2]))
            background_cos.append(float(cos[n - 1]))
            trials.append(cos)
    inl, nb, bg = map(np.asarray, (inlier_cos, neighbour_cos, background_cos))
    sweep = []
    for tau in taus:
        fallback = float(np.mean([not (c > tau).any() for c in trials]))
        sweep.append({"tau": tau, "paraphrases_kept": round(float((inl > tau).mean()), 3),
                      "neighbours_dropped": round(float((nb <= tau).mean()), 3),
                      "background_dropped": round(float((bg <= tau).mean()), 3), "fallback_rate": round(fallback, 3)})
    pct = lambda a: {p: round(float(np.percentile(a, p)), 3) for p in (5, 25, 50, 75, 95)}
    print(json.dumps({"encoder": encoder.name, "descriptions_per_object": 10, "outlier_fraction": 0.2,
                      "cos_to_mean_percentiles": {"paraphrase": pct(inl), "neighbour": pct(nb), "background": pct(bg)},
                      "sweep": sweep}, indent=1))


if __name__ == "__main__":
    main()
