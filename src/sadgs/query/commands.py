"""`sadgs query RUN "text"` (relevancy maps, masks, localization) and `sadgs export RUN --query "text"` (PLY).

Outputs of a query go to `RUN/query/<slug>/`: per view `<stem>_relevancy.png` (turbo colour map of r in
[0, 1]), `<stem>_overlay.png` (the photo with the relevant part tinted and a cross at the most relevant
pixel), `<stem>_mask.png` (r > f_fg), `<stem>_relevancy.npy` (float32 H×W), and `query.json` (settings,
per-view 2D localization, the 3D position of the most relevant Gaussian).
"""

from __future__ import annotations

import hashlib
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated

import tyro

from sadgs.config import PresetName, QueryConfig, TextEncoderConfig


def query_slug(text: str) -> str:
    """A folder name for a query: lowercase words joined by '_', or a hash when nothing is left."""
    slug = re.sub(r"[^a-z0-9]+", "_", text.lower()).strip("_")[:60]
    return slug or "q_" + hashlib.sha1(text.encode("utf-8")).hexdigest()[:8]


@dataclass
class QueryCommand:
    """Query a trained semantic field with a text: relevancy, mask and localization per view."""

    run_dir: Annotated[Path, tyro.conf.Positional, tyro.conf.arg(metavar="RUN")]
    """Run folder with a complete semantic stage."""
    text: Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="TEXT")]
    """What to look for, e.g. "red apple"."""
    views: tuple[str, ...] = ()
    """Image names (or stems) to render; default: the test views, or all views when the scene has none."""
    query: QueryConfig = field(default_factory=QueryConfig)
    text_encoder: TextEncoderConfig = field(default_factory=TextEncoderConfig)
    """Device and batch size only: the encoder itself is the one φ was trained against (head.json)."""
    preset: PresetName = "paper"

    def run(self) -> int:
        from sadgs.query.stage import run_query

        run_query(self.run_dir, self.text, self.views, self.query, self.text_encoder)
        return 0


@dataclass
class ExportCommand:
    """Write the Gaussians selected by a text query (per-Gaussian relevancy > f_fg) as a standard 3DGS PLY."""

    run_dir: Annotated[Path, tyro.conf.Positional, tyro.conf.arg(metavar="RUN")]
    """Run folder with a complete semantic stage."""
    text: Annotated[str, tyro.conf.arg(name="query", metavar="TEXT")]
    """What to export, e.g. "red apple"."""
    out: Path
    """Output PLY file."""
    query: QueryConfig = field(default_factory=QueryConfig)
    text_encoder: TextEncoderConfig = field(default_factory=TextEncoderConfig)
    """Device and batch size only: the encoder itself is the one φ was trained against (head.json)."""
    preset: PresetName = "paper"

    def run(self) -> int:
        from sadgs.query.stage import export_query

        export_query(self.run_dir, self.text, self.out, self.query, self.text_encoder)
        return 0
