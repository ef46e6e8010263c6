"""Markdown tables of protocol results, for the CLI and for run reports (values in percent, as papers print them)."""

from __future__ import annotations

from typing import Optional, Sequence

from sadgs.evaluation.aggregation import FRAME_MEAN, NOTE, QUERY_MEAN
from sadgs.evaluation.protocols import ProtocolResult


def _percent(value: Optional[float]) -> str:
    return "–" if value is None else f"{100.0 * value:.2f}"


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(str(c).replace("|", "\\|") for c in row) + " |" for row in rows]
    return "\n".join(lines) + "\n"


def summary_table(results: Sequence[ProtocolResult]) -> str:
    """One row per protocol: frames, queries, mIoU and localization (%) as the query mean (the protocol's own
    number) and the frame mean, pixel accuracy (%), missing maps; then the line that defines the two means."""
    rows = []
    for r in results:
        frame_mean = r.frame_mean()
        rows.append([r.protocol, str(len(r.frames)), str(len(r.pairs)), _percent(r.miou), _percent(r.localization_accuracy),
                     _percent(frame_mean["miou"]), _percent(frame_mean["localization_accuracy"]),  # type: ignore[arg-type]
                     _percent(r.pixel_accuracy), str(r.n_missing)])
    header = ["protocol", "frames", "queries", f"mIoU (%), {QUERY_MEAN}", f"loc. acc. (%), {QUERY_MEAN}",
              f"mIoU (%), {FRAME_MEAN}", f"loc. acc. (%), {FRAME_MEAN}", "pixel acc. (%)", "missing"]
    return markdown_table(header, rows) + "\n" + NOTE + "\n"


def category_table(result: ProtocolResult) -> str:
    """One row per query text: how many frames label it, its mean IoU and hit rate (%)."""
    rows = [
        [name, str(s["pairs"]), _percent(s["miou"]), _percent(s["localization_accuracy"])]  # type: ignore[arg-type]
        for name, s in result.per_category().items()
    ]
    return markdown_table(["query", "pairs", "mIoU (%)", "loc. acc. (%)"], rows)
