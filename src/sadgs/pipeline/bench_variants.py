"""The variants of `sadgs bench synthetic`: what each changes in the semantic config (geometry and priors are shared
by every variant of a cell's scene)."""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Callable

from sadgs.config import SemanticConfig


def _gsfl(scfg: SemanticConfig, targets: str = "anchor", method: str = "distill", **changes: Any) -> SemanticConfig:
    return dataclasses.replace(scfg, method=method, targets=targets, gsfl=dataclasses.replace(scfg.gsfl, **changes))


VARIANTS: dict[str, Callable[[SemanticConfig], SemanticConfig]] = {
    "per-view targets": lambda s: _gsfl(s, "per-view", enabled=False),
    "SAD only": lambda s: _gsfl(s, enabled=False),
    "SAD+GSFL": lambda s: _gsfl(s, enabled=True),
    "SAD+GSFL absolute ∇D": lambda s: _gsfl(s, enabled=True, depth_term="absolute"),
    "SAD+GSFL relative ∇D/D": lambda s: _gsfl(s, enabled=True, depth_term="relative"),
    "SAD+GSFL w/o gate 1": lambda s: _gsfl(s, enabled=True, gate1=False),
    "SAD+GSFL w/o gate 2": lambda s: _gsfl(s, enabled=True, gate2=False),
    "SAD+GSFL w/o gate 3": lambda s: _gsfl(s, enabled=True, gate3=False),
    "SAD+GSFL w/o anchor EMA": lambda s: _gsfl(s, enabled=True, anchor_ema=False),
    "lift": lambda s: _gsfl(s, method="lift", enabled=False),
    "lift+GSFL": lambda s: _gsfl(s, method="lift", enabled=True),
    "lift+GSFL w/o gate 1": lambda s: _gsfl(s, method="lift", enabled=True, gate1=False),
}
"""Benchmark variant → how it changes the semantic config (geometry and priors are shared): `per-view`, `SAD`
variants distil (`--semantic.method distill`), `lift` variants lift the anchors in closed form with GSFL as
rounds. `SAD+GSFL` and the ablations keep the configured geometric term (`--semantic.gsfl.depth-term`); the two
named ones set it. `adaptive` variants use `--semantic.gsfl.gates adaptive`, `w/o <part>` without that part."""


def _adaptive_variants() -> dict[str, Callable[[SemanticConfig], SemanticConfig]]:
    """`<method> adaptive` and, per part, `<method> adaptive w/o <part>` for both methods."""
    parts = {"relative gate 1": "relative-gate1", "pair margin": "pair-margin", "background": "background"}
    variants: dict[str, Callable[[SemanticConfig], SemanticConfig]] = {}
    for method, name in (("distill", "SAD+GSFL"), ("lift", "lift+GSFL")):
        variants[f"{name} adaptive"] = functools.partial(_gsfl, method=method, enabled=True, gates="adaptive")
        for part, flag in parts.items():
            variants[f"{name} adaptive w/o {part}"] = functools.partial(
                _gsfl, method=method, enabled=True, gates="adaptive", adaptive_without=(flag,))
    return variants


VARIANTS.update(_adaptive_variants())

DEFAULT_VARIANTS = ("per-view targets", "SAD only", "SAD+GSFL", "SAD+GSFL w/o gate 1", "SAD+GSFL w/o gate 2",
                    "SAD+GSFL w/o gate 3")
