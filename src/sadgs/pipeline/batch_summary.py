"""What `sadgs batch` writes next to the run folders: summary.json, summary.md and summary_miou.png.

    summary.json  {"manifest": ..., "scenes": {name: {"status": "complete"|"failed"|"interrupted"|"pending",
                   "error", "miou", "loc_acc", "queries", "psnr", "seconds", "stages": {stage: seconds}, "attempts",
                   "skipped", "run"}}, "mean": {"miou", "loc_acc", "psnr", "seconds", "complete", "failed"},
                   "headline": {"scene_mean": {"miou", "loc_acc", "scenes", "queries"},
                                "query_mean": {"miou", "loc_acc", "scenes", "queries"}}}
    summary.md    the table a paper prints: per scene, the scene mean and the query mean: mIoU, localization,
                  queries, PSNR, stage times, status
    summary_miou.png  per-scene mIoU bars (failed scenes marked), the scene mean dashed, the query mean dotted

The numbers of a scene are its run's report.json (`sadgs.pipeline.report.report_numbers`): mIoU and
localization of the run's main protocol with the number of queries (labelled (frame, query) pairs) they
average, test PSNR of the geometry, the seconds of its complete stages. `mean` is over the complete scenes that
have the number. `headline` gives mIoU and localization both ways (`sadgs.evaluation.aggregation`): the scene
mean (the mean of the per-scene numbers, = `mean`; the papers' per-scene tables) and the query mean (pooled
over all queries of those scenes), each with its numbers
of scenes and queries. Rewritten after every scene that finishes.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Optional

from sadgs.evaluation.aggregation import QUERY_MEAN, SCENE_MEAN, mean_of_means, pooled_mean
from sadgs.io import write_figure, write_json, write_text

STAGE_COLUMNS = ("geometry", "priors", "semantic", "query", "eval")
"""Stage-time columns of summary.md; `eval` is the sum of every protocol's evaluation."""
MEAN_KEYS = ("miou", "loc_acc", "psnr", "seconds")
CHART = "summary_miou.png"


def scene_record(status: str, *, error: Optional[str] = None, numbers: Optional[dict[str, Any]] = None,
                 attempts: int = 0, skipped: bool = False, run: Optional[Path] = None) -> dict[str, Any]:
    """One scene's entry of summary.json from its status and its run's report numbers."""
    numbers = numbers or {}
    semantic = numbers.get("semantic") or {}
    stages = {k: v for k, v in (numbers.get("stages") or {}).items() if v is not None}
    queries = semantic.get("queries")
    if queries is None:  # a report.json from before it recorded them: its main protocol's pair count
        queries = ((numbers.get("eval") or {}).get(semantic.get("protocol")) or {}).get("pairs")
    record = {
        "status": status,
        "error": error,
        "miou": semantic.get("miou"),
        "loc_acc": semantic.get("loc_acc"),
        "queries": queries,
        "psnr": (numbers.get("geometry") or {}).get("psnr"),
        "seconds": round(sum(stages.values()), 2) if stages else None,
        "stages": stages,
        "attempts": attempts,
        "skipped": skipped,
        "run": str(run) if run else None,
    }
    return record


def mean_record(scenes: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """Mean of each number over the complete scenes that have it."""
    complete = [s for s in scenes.values() if s["status"] == "complete"]
    mean: dict[str, Any] = {key: mean_of_means([s.get(key) for s in complete]) for key in MEAN_KEYS}
    mean["complete"] = len(complete)
    mean["failed"] = sum(s["status"] == "failed" for s in scenes.values())
    return mean


def headline_record(scenes: dict[str, dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """mIoU and localization over the complete scenes that have an mIoU, as the scene mean (each scene once: the
    papers' per-scene tables) and as the query mean (each labelled (frame, query) pair once, pooled over the
    scenes whose query count is known), each with its numbers of scenes and queries."""
    scored = [s for s in scenes.values() if s["status"] == "complete" and s.get("miou") is not None]
    pooled = [s for s in scored if s.get("queries")]
    return {
        "scene_mean": {"miou": mean_of_means([s["miou"] for s in scored]),
                       "loc_acc": mean_of_means([s.get("loc_acc") for s in scored]),
                       "scenes": len(scored), "queries": sum(s.get("queries") or 0 for s in scored)},
        "query_mean": {"miou": pooled_mean([s["miou"] for s in pooled], [s["queries"] for s in pooled]),
                       "loc_acc": pooled_mean([s.get("loc_acc") for s in pooled], [s["queries"] for s in pooled]),
                       "scenes": len(pooled), "queries": sum(s["queries"] for s in pooled)},
    }


def _stage_seconds(record: dict[str, Any], column: str) -> Optional[float]:
    stages = record.get("stages") or {}
    if column == "eval":
        values = [v for k, v in stages.items() if k.startswith("eval-")]
        return sum(values) if values else None
    return stages.get(column)


def _cell(value: Optional[float], scale: float = 1.0, digits: int = 1) -> str:
    return "–" if value is None else f"{scale * value:.{digits}f}"


def _count(value: Optional[int]) -> str:
    return "–" if value is None else str(value)


def summary_markdown(summary: dict[str, Any]) -> str:
    scenes, mean = summary["scenes"], summary["mean"]
    by_scene, by_query = summary["headline"]["scene_mean"], summary["headline"]["query_mean"]
    header = (["scene", "status", "mIoU (%)", "loc. acc. (%)", "queries", "PSNR (dB)"] + [f"{c} (s)" for c in STAGE_COLUMNS]
              + ["total (s)"])
    lines = [f"# sadgs batch: {Path(summary['manifest']).name}", "",
             f"{mean['complete']} of {len(scenes)} scenes complete, {mean['failed']} failed. mIoU and localization: "
             "each run's main protocol (LERF-OVS when it was scored with it), per scene the mean over its queries "
             "(labelled (frame, query) pairs); PSNR: the geometry's test views.", "",
             f"Two headline means: the **{SCENE_MEAN}** counts each scene once (the papers' per-scene tables); the "
             f"**{QUERY_MEAN}** counts each query once, pooled over all scenes.", "",
             "| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    for name, s in scenes.items():
        status = s["status"] + (" (skipped)" if s.get("skipped") else "")
        cells = [name, status, _cell(s["miou"], 100), _cell(s["loc_acc"], 100), _count(s.get("queries")),
                 _cell(s["psnr"], digits=2)]
        cells += [_cell(_stage_seconds(s, c)) for c in STAGE_COLUMNS] + [_cell(s["seconds"])]
        lines.append("| " + " | ".join(cells) + " |")
    rows = [
        [f"**{SCENE_MEAN}**", f"{mean['complete']} complete", _cell(by_scene["miou"], 100), _cell(by_scene["loc_acc"], 100),
         _count(by_scene["queries"]), _cell(mean["psnr"], digits=2)] + [""] * len(STAGE_COLUMNS) + [_cell(mean["seconds"])],
        [f"**{QUERY_MEAN}**", f"{by_query['scenes']} scenes", _cell(by_query["miou"], 100), _cell(by_query["loc_acc"], 100),
         _count(by_query["queries"]), ""] + [""] * len(STAGE_COLUMNS) + [""],
    ]
    lines += ["| " + " | ".join(cells) + " |" for cells in rows] + [""]
    errors = [(name, s) for name, s in scenes.items() if s.get("error")]
    if errors:
        lines += ["## Errors", ""] + [f"- **{name}** ({s['status']}, {s['attempts']} attempt"
                                      f"{'' if s['attempts'] == 1 else 's'}): {s['error']}" for name, s in errors] + [""]
    lines += [f"![per-scene mIoU]({CHART})", ""]
    return "\n".join(lines)


def write_chart(path: Path, summary: dict[str, Any]) -> None:
    """Per-scene mIoU bars, large and labelled; a scene without a number gets a grey marker with its status."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scenes, mean, by_query = summary["scenes"], summary["mean"], summary["headline"]["query_mean"]
    names = list(scenes)
    fig, ax = plt.subplots(figsize=(max(7.0, 1.3 * len(names) + 2), 5.5))
    colours = plt.get_cmap("tab10")
    for i, name in enumerate(names):
        s = scenes[name]
        if s["miou"] is not None:
            height = 100 * s["miou"]
            ax.bar(i, height, color=colours(i % 10), edgecolor="black", linewidth=1.2, width=0.7)
            ax.text(i, height + 1.5, f"{height:.1f}", ha="center", va="bottom", fontsize=13, fontweight="bold")
        else:
            ax.bar(i, 4, color="#d0d0d0", edgecolor="#707070", hatch="//", width=0.7)
            ax.text(i, 6, s["status"], ha="center", va="bottom", fontsize=12, color="#b00000")
    if mean["miou"] is not None:
        ax.axhline(100 * mean["miou"], color="black", linestyle="--", linewidth=1.5,
                   label=f"{SCENE_MEAN} {100 * mean['miou']:.1f}% over {mean['complete']} complete")
        if by_query["miou"] is not None:
            ax.axhline(100 * by_query["miou"], color="#555555", linestyle=":", linewidth=2.0,
                       label=f"{QUERY_MEAN} {100 * by_query['miou']:.1f}% over {by_query['queries']} queries")
        ax.legend(fontsize=12, loc="upper right")
    ax.set_xticks(range(len(names)), names, fontsize=13, rotation=20 if len(names) > 6 else 0)
    ax.set_ylim(0, 110)
    ax.set_ylabel("mIoU (%)", fontsize=14)
    ax.tick_params(axis="y", labelsize=12)
    ax.set_title(f"sadgs batch {Path(summary['manifest']).name}: mIoU per scene", fontsize=15)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    write_figure(path, fig, dpi=120)


def write_summary(out: Path, manifest: Path, scenes: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """Write summary.json, summary.md and the mIoU chart into `out`; returns the JSON."""
    summary = {"manifest": str(manifest), "scenes": scenes, "mean": mean_record(scenes), "headline": headline_record(scenes)}
    write_chart(Path(out) / CHART, summary)
    write_json(Path(out) / "summary.json", summary)
    write_text(Path(out) / "summary.md", summary_markdown(summary))
    return summary
