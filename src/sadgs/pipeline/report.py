"""A run's report: `RUN/report.md` (stages, numbers, figures, evaluation tables, query overlays) and
`RUN/report.json` (`{"stages": {name: seconds}, "geometry": {"psnr", ...}, "semantic": {"miou", "loc_acc",
"queries", "aggregation", "relevancy", "per_query": {query: {"miou", "loc_acc", "pairs"}}, ...}}`; `miou` and
`loc_acc` are the main protocol's query mean over its `queries` labelled (frame, query) pairs, which `aggregation`
names (`sadgs.evaluation.aggregation`), `relevancy` is the mode the scored protocol decoded with, `canonical` or
`scene`, and `pairs` the labelled frames a query is scored on).

The report is rebuilt from what the run folder holds (manifest, each stage's metrics.json, `eval/*.md`,
`query/*/query.json`), so any command that adds to a run can refresh it and nothing is lost.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Optional

from sadgs.evaluation.aggregation import QUERY_MEAN, SCENE_MEAN
from sadgs.io import read_json, write_json, write_text
from sadgs.run_folder import RunFolder

MAIN_PROTOCOL = "lerf-ovs"
"""The protocol whose numbers `report.json` lists as the semantic mIoU and localization accuracy."""
OVERLAYS_PER_QUERY = 3
"""Overlay images shown per query in the report (the query folder holds one per rendered view)."""


def label_error(truth: Optional[dict[str, Any]]) -> tuple[Optional[float], Optional[float]]:
    """Tracker-label error before and after GSFL's relabelling, from the semantic stage's ground-truth counts.

    Over tracker-foreground pixels: before = wrong / (right + wrong); after = (wrong − fixed + broken) / (right + wrong).
    """
    if not truth:
        return None, None
    total = truth["right"] + truth["wrong"]
    if total == 0:
        return None, None
    return truth["wrong"] / total, (truth["wrong"] - truth["fixed"] + truth["broken"]) / total


def _metrics(run: RunFolder, stage: str) -> dict[str, Any]:
    path = run.root / stage / "metrics.json"
    return read_json(path) if path.is_file() else {}


def _fmt(value: Any, digits: int = 2, scale: float = 1.0) -> str:
    if value is None or isinstance(value, str):
        return "–"
    return f"{scale * float(value):.{digits}f}"


def _link(run: RunFolder, rel: str, alt: str) -> list[str]:
    return [f"![{alt}]({rel})", ""] if (run.root / rel).is_file() else []


def report_numbers(run: RunFolder) -> dict[str, Any]:
    """What `report.json` holds: stage seconds, geometry and semantic key numbers, every protocol's totals."""
    stages = {name: entry.get("seconds") for name, entry in run.manifest().get("stages", {}).items()
              if entry.get("status") == "complete"}
    geometry = _metrics(run, "geometry")
    semantic = _metrics(run, "semantic")
    scored = {p.stem: read_json(p) for p in sorted((run.root / "eval").glob("*.json"))
              if not p.stem.endswith("_sweep")} if (run.root / "eval").is_dir() else {}
    evals = {name: result["summary"] for name, result in scored.items()}
    main_result = scored.get(MAIN_PROTOCOL) or next(iter(scored.values()), {})
    main = main_result.get("summary", {})
    per_query = {q: {"miou": v.get("miou"), "loc_acc": v.get("localization_accuracy"), "pairs": v.get("pairs")}
                 for q, v in main_result.get("per_category", {}).items()}
    before, after = label_error(semantic.get("gsfl_truth"))
    return {
        "stages": stages,
        "geometry": {k: geometry.get(k) for k in ("psnr", "ssim", "n_gaussians", "iterations")},
        "semantic": {
            "miou": main.get("miou"),
            "loc_acc": main.get("localization_accuracy"),
            "queries": main.get("pairs"),
            "aggregation": main.get("aggregation", QUERY_MEAN) if main else None,  # files before it was named: the same
            "protocol": main.get("protocol"),
            "relevancy": main_result.get("relevancy", "canonical") if main_result else None,
            "per_query": per_query,
            "method": semantic.get("method", "distill"),
            "iterations": semantic.get("iterations"),
            "targets": semantic.get("targets"),
            "gsfl": semantic.get("gsfl"),
            "tracker_label_error_before": before,
            "tracker_label_error_after": after,
            "gsfl_truth": semantic.get("gsfl_truth"),
        },
        "eval": evals,
    }


def _query_section(run: RunFolder) -> list[str]:
    folders = sorted(p.parent for p in (run.root / "query").glob("*/query.json")) if (run.root / "query").is_dir() else []
    lines: list[str] = []
    for folder in folders:
        summary = read_json(folder / "query.json")
        overlays = sorted(folder.glob("*_overlay.png"))[:OVERLAYS_PER_QUERY]
        g = summary.get("gaussian", {})
        mode = summary.get("relevancy", "canonical")
        lines += [f"**\"{summary['query']}\"** ({mode} relevancy, T = {_fmt(summary.get('temperature'), 3)}): "
                  f"{g.get('selected', '?')} of {g.get('total', '?')} Gaussians above relevancy "
                  f"{_fmt(summary.get('relevancy_threshold'), 3)}; most relevant Gaussian r = {g.get('relevancy', '?')}", ""]
        figure = folder / "figure.png"
        if figure.is_file():
            lines += [f'<img src="{figure.relative_to(run.root).as_posix()}" width="100%" alt="{summary["query"]}: '
                      'RGB with mask outline, relevancy, mask">', ""]
        lines += [" ".join(f"![{summary['query']} {p.stem}]({p.relative_to(run.root).as_posix()})" for p in overlays), ""]
        alone = folder / "object.png"
        if alone.is_file():
            found = summary.get("object", {})
            lines += [f"The object in 3D ({found.get('gaussians', '?')} Gaussians, what `sadgs export` writes), rendered alone:", "",
                      f'<img src="{alone.relative_to(run.root).as_posix()}" width="100%" alt="{summary["query"]} in 3D">', ""]
    return (["## Queries", ""] + lines) if lines else []


def _consensus_table(run: RunFolder) -> list[str]:
    """Per object, the descriptions the consensus threshold τ kept and dropped (`priors/anchors.json`)."""
    from sadgs.priors.anchors import consensus_rows, load_anchors

    if not (run.root / "priors" / "anchors.json").is_file():
        return []
    anchors = load_anchors(run.root / "priors")
    lines = [f"Consensus anchors in `{anchors.encoder}` at τ = {anchors.tau}: descriptions kept and dropped per object"
             + (f" (no consensus, all used: ids {anchors.fallback})" if anchors.fallback else "") + ".", "",
             "| id | object | kept | dropped |", "|---|---|---|---|"]
    lines += [f"| {i} | {name} | {kept} | {dropped} |" for i, name, kept, dropped in consensus_rows(anchors)]
    return lines + [""]


def write_run_report(run: RunFolder) -> Path:
    """Write `RUN/report.md` and `RUN/report.json` from the run's current contents; returns the .md path."""
    numbers = report_numbers(run)
    manifest = run.manifest()
    title = "sadgs demo" if "scene" in manifest.get("stages", {}) else "sadgs run"
    lines = [f"# {title}: {run.root.name}", ""]
    if manifest.get("data"):
        lines += [f"Scene: `{manifest['data']}`", ""]
    lines += ["## Stages", "", "| stage | status | seconds |", "|---|---|---|"]
    for name, entry in manifest.get("stages", {}).items():
        lines.append(f"| {name} | {entry.get('status')} | {_fmt(entry.get('seconds'), 1)} |")
    total = sum(v for v in numbers["stages"].values() if v)
    lines += [f"| **total (complete stages)** | | {total:.1f} |", ""]

    geometry = _metrics(run, "geometry")
    if geometry:
        lines += ["## Geometry", "",
                  f"Test PSNR {_fmt(geometry.get('psnr'))} dB, SSIM {_fmt(geometry.get('ssim'), 4)}, "
                  + (f"{geometry.get('n_gaussians')} Gaussians imported from `{geometry['imported_from']['path']}`."
                     if geometry.get("imported_from") else
                     f"{geometry.get('n_gaussians')} Gaussians after {geometry.get('iterations')} iterations "
                     f"({_fmt(geometry.get('it_per_s'), 1)} it/s, {geometry.get('device')}, {geometry.get('backend')})."), ""]
        lines += _link(run, "geometry/training_curve.png", "geometry training curve")
    priors = manifest.get("stages", {}).get("priors", {}).get("metrics", {})
    if priors:
        lines += ["## Priors", "",
                  f"{priors.get('tracks')} tracks, {priors.get('described_tracks')} described with "
                  f"{priors.get('descriptions')} descriptions.", ""]
        lines += _consensus_table(run)
        lines += _link(run, "priors/anchor_similarity.png", "anchor similarity")
    semantic = _metrics(run, "semantic")
    if semantic:
        sem = numbers["semantic"]
        if semantic.get("method") == "lift":
            summary = (f"Lifted (`--semantic.method lift`) in {_fmt(semantic.get('train_seconds'), 1)} s, "
                       f"{semantic.get('rounds')} GSFL rounds, {semantic.get('objects_per_gaussian')} objects kept per "
                       f"Gaussian; {_fmt(semantic.get('mask_agreement'), 1, 100)}% of the labelled training pixels "
                       "render their tracked label's largest weight.")
        else:
            summary = (f"{semantic.get('iterations')} iterations, targets `{semantic.get('targets')}`, GSFL "
                       f"{'on' if semantic.get('gsfl') else 'off'}; loss {_fmt(semantic.get('loss_first_tenth'), 4)} → "
                       f"{_fmt(semantic.get('loss_last_tenth'), 4)} ({_fmt(semantic.get('ms_per_iteration'), 0)} ms/iteration).")
        lines += ["## Semantic field", "", summary, ""]
        if sem["tracker_label_error_before"] is not None:
            t = semantic["gsfl_truth"]
            lines += [f"Tracker-label error vs ground truth: {_fmt(sem['tracker_label_error_before'], 2, 100)}% of tracker "
                      f"pixels before GSFL → {_fmt(sem['tracker_label_error_after'], 2, 100)}% after "
                      f"(fixed {t['fixed']} of {t['wrong']} wrong pixels, broke {t['broken']} of {t['right']} right ones).", ""]
        lines += _link(run, "semantic/loss.png", "semantic loss") + _link(run, "semantic/gsfl.png", "GSFL curves")
    eval_dir = run.root / "eval"
    tables = sorted(eval_dir.glob("*.md")) if eval_dir.is_dir() else []
    if tables:
        lines += ["## Evaluation", ""]
        sem = numbers["semantic"]
        if sem["miou"] is not None:
            localization = f" and localization {_fmt(sem['loc_acc'], 2, 100)}%" if sem["loc_acc"] is not None else ""
            lines += [f"Headline (`report.json`, {sem['protocol']}): mIoU {_fmt(sem['miou'], 2, 100)}%{localization}, "
                      f"the {sem['aggregation']} over {sem['queries']} queries (labelled (frame, query) pairs): the "
                      f"protocol's own number for this scene. Over several scenes `sadgs batch` gives the {SCENE_MEAN} "
                      f"and the {QUERY_MEAN}.", ""]
        for table in tables:
            lines += [table.read_text().rstrip(), ""]
            lines += _link(run, f"eval/{table.stem}_sweep.png", f"{table.stem} decoding sweep")
    lines += _query_section(run)
    path = run.root / "report.md"
    write_text(path, "\n".join(lines).rstrip() + "\n")
    write_json(run.root / "report.json", numbers)
    return path
