"""`sadgs query RUN --queries "text"` (relevancy maps, masks, localization, figures) and `sadgs export RUN --queries
"text" --out F.ply` (the queried object's Gaussians as a PLY).

Both start from the run's recorded config (its relevancy mode, temperature, canonical phrases and relevancy
threshold; T and the threshold are derived from the run when recorded as None); a flag given here overrides
it. Outputs of a query go to `RUN/query/<slug>/`, rendered at `--query.image-size` pixels on the long side:
per view `<stem>_relevancy.png` (turbo colour map over the query's range), `<stem>_overlay.png` (the RGB
render with the mask outlined and the most relevant pixel marked), `<stem>_mask.png` (r > the relevancy
threshold), `<stem>_relevancy.npy` (float32 H×W); `figure.png` (RGB / relevancy with colour bar / mask, side
by side over a few views); `object.png` (the extracted object rendered alone); and `query.json` (settings,
per-view mask area and best pixel, the 3D position of the most relevant Gaussian).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated

import tyro

from sadgs.config import DecodingConfig, QueryConfig, RuntimeConfig


@dataclass
class QueryCommand:
    """Query a trained semantic field with text: relevancy, mask and localization per view, and in 3D."""

    run_dir: Annotated[Path, tyro.conf.Positional, tyro.conf.arg(metavar="RUN")]
    """Run folder with a complete semantic stage."""
    queries: Annotated[tuple[str, ...], tyro.conf.arg(metavar="TEXT")]
    """What to look for, e.g. --queries "red apple" "plate"."""
    views: tuple[str, ...] = ()
    """Image names (or stems) to render; default: the test views, or all views when the scene has none."""
    runtime: RuntimeConfig = field(default_factory=RuntimeConfig)
    decoding: DecodingConfig = field(default_factory=DecodingConfig)
    query: QueryConfig = field(default_factory=QueryConfig)

    def run(self) -> int:
        from sadgs.config import with_sections
        from sadgs.query.stage import run_query
        from sadgs.run_folder import RunFolder
        from sadgs.runtime import start_runtime

        cfg = with_sections(RunFolder(self.run_dir).load_config(), self)
        run_query(self.run_dir, self.queries, self.views, cfg, start_runtime(cfg.runtime))
        return 0


@dataclass
class ExportCommand:
    """Write the Gaussians that make up the queried object (their blending weight over the training views lies
    mostly inside the query's 2D masks; the connected part around the best match; with several queries, the
    union) as a standard 3DGS PLY."""

    run_dir: Annotated[Path, tyro.conf.Positional, tyro.conf.arg(metavar="RUN")]
    """Run folder with a complete semantic stage."""
    queries: Annotated[tuple[str, ...], tyro.conf.arg(metavar="TEXT")]
    """What to export, e.g. --queries "red apple"."""
    out: Path
    """Output PLY file."""
    runtime: RuntimeConfig = field(default_factory=RuntimeConfig)
    decoding: DecodingConfig = field(default_factory=DecodingConfig)
    query: QueryConfig = field(default_factory=QueryConfig)

    def run(self) -> int:
        from sadgs.config import with_sections
        from sadgs.query.stage import export_query
        from sadgs.run_folder import RunFolder
        from sadgs.runtime import start_runtime

        cfg = with_sections(RunFolder(self.run_dir).load_config(), self)
        export_query(self.run_dir, self.queries, self.out, cfg, start_runtime(cfg.runtime))
        return 0
