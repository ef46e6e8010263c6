"""Markdown tables of protocol results, for the CLI and for run reports (values in percent, as papers print them)."""

from __future__ import annotations

from typing import Optional, Sequence

from sadgs.evaluation.protocols import ProtocolResult


def _percent(value: Optional[float]) -> str:
    return "–" if value is None else f"{100.0 * value:.2f}"


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(str(c).replace("|", "\\|") for c in row) + " |" for row in rows]
    return "\n".join(lines) + "\n"


def summary_table(results: Sequence[ProtocolResult]) -> str:
    """One row per protocol: frames, pairs, mIoU, localization and pixel accuracy (%), missing maps."""
    rows = [
        [r.protocol, str(len(r.frames)), str(len(r.pairs)), _percent(r.miou), _percent(r.localization_accuracy),
         _percent(r.pixel_accuracy), str(r.n_missing)]
        for r in results
    ]
    return markdown_table(["protocol", "frames", "pairs", "mIoU (%)", "loc. acc. (%)", "pixel acc. (%)", "missing"], rows)


def category_table(result: ProtocolResult) -> str:
    """One row per query text: how many frames label it, its mean IoU and hit rate (%)."""
    rows = [
        [name, str(s["pairs"]), _percent(s["miou"]), _percent(s["localization_accuracy"])]  # type: ignore[arg-type]
        for name, s in result.per_category().items()
    ]
    return markdown_table(["query", "pairs", "mIoU (%)", "loc. acc. (%)"], rows)
