"""The numbers of `sadgs bench synthetic`: one cell's, their mean ± std over seeds, the markdown (bench.md, and a
results page with where and how it was measured at the top) and the figure. Everything but a cell's numbers
reads bench.json only, so a page is regenerated from the JSON."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Optional, Sequence

import numpy as np

from sadgs.run_folder import RunFolder

METRICS = (("miou", "mIoU (%)"), ("loc_acc", "loc. acc. (%)"), ("gsfl_fixed_share", "GSFL fixed (% of wrong)"),
           ("gsfl_broken_share", "GSFL broke (% of right)"), ("gsfl_fixed_share_of_fixable", "fixed (% of wrong on objects)"),
           ("stopped_gate1", "wrong: C ≥ τ_conf (%)"), ("stopped_gate2", "wrong: s* < τ_acc (%)"),
           ("stopped_gate3", "wrong: margin < δ (%)"), ("wrong_on_background", "wrong on background (%)"),
           ("label_error_before", "tracker-label error (%)"), ("label_error_after", "after GSFL (%)"))
"""bench.json's per-cell numbers and their table headings. The `stopped_*` shares are of the tracker's wrong pixels
in GSFL's final pass: not a candidate (Gate 1), candidate with s_k* < τ_acc (Gate 2's test), candidate with
s_k* − s_(2) < δ (Gate 3's test; the last two overlap and are counted whether or not the gate is on);
`wrong_on_background`: wrong pixels on true background, which only the adaptive gates' background target can fix
(the paper's relabel only to an anchor)."""


def _mean_std(values: Sequence[Optional[float]]) -> tuple[Optional[float], Optional[float], int]:
    """Mean and sample standard deviation (ddof = 1; 0 for one seed) over the seeds that have the value."""
    present = [float(v) for v in values if v is not None]
    if not present:
        return None, None, 0
    return float(np.mean(present)), float(np.std(present, ddof=1)) if len(present) > 1 else 0.0, len(present)


def cell_numbers(run: RunFolder) -> dict[str, Optional[float]]:
    """One cell's numbers (`METRICS`) from its report and GSFL's ground-truth counts."""
    from sadgs.pipeline.report import report_numbers

    sem = report_numbers(run)["semantic"]
    truth = sem.get("gsfl_truth")
    numbers: dict[str, Optional[float]] = {"miou": sem["miou"], "loc_acc": sem["loc_acc"],
                                           "label_error_before": sem["tracker_label_error_before"],
                                           "label_error_after": sem["tracker_label_error_after"]}
    wrong = truth["wrong"] if truth else 0
    fixable = wrong - truth["wrong_on_background"] if truth else 0

    def share(count: str, of: int) -> Optional[float]:
        return truth[count] / of if truth and of else None

    numbers.update(
        gsfl_fixed_share=share("fixed", wrong),
        gsfl_broken_share=share("broken", truth["right"]) if truth else None,
        gsfl_fixed_share_of_fixable=(truth["fixed"] - truth.get("fixed_on_background", 0)) / fixable
        if truth and fixable else None,
        stopped_gate1=share("wrong_not_candidate", wrong),
        stopped_gate2=share("wrong_low_similarity", wrong),
        stopped_gate3=share("wrong_small_margin", wrong),
        wrong_on_background=share("wrong_on_background", wrong),
    )
    return numbers


def bench_table(per_seed: dict[str, dict[str, dict[str, Optional[float]]]], variants: Sequence[str],
                metrics: Sequence[tuple[str, str]] = METRICS) -> tuple[str, dict]:
    """Markdown table and JSON summary (mean, std, seeds, per_seed) over seeds per variant and metric."""
    summary: dict[str, dict[str, Any]] = {}
    for name in variants:
        summary[name] = {}
        for key, _ in metrics:
            values = {seed: per_seed[seed][name][key] for seed in per_seed if name in per_seed[seed]}
            mean, std, n = _mean_std(list(values.values()))
            summary[name][key] = {"mean": mean, "std": std, "seeds": n, "per_seed": values}
    return summary_table(summary, variants, metrics), summary


def summary_table(summary: dict[str, dict[str, Any]], variants: Sequence[str],
                  metrics: Sequence[tuple[str, str]] = METRICS) -> str:
    """One failure mode's markdown table: a row per variant, `mean ± std` (in %) per metric, – where none."""
    header = ["variant"] + [label for _, label in metrics]
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    for name in variants:
        cells = [summary[name][key] for key, _ in metrics]
        lines.append("| " + " | ".join([name] + ["–" if c["mean"] is None else f"{100 * c['mean']:.1f} ± {100 * c['std']:.1f}"
                                               for c in cells]) + " |")
    return "\n".join(lines) + "\n"


SPEC_NOISE = "spec"
"""The mode name of cells made with the spec's own noise (no --failures)."""
SPEC_NOISE_HEADING = {SPEC_NOISE: "the spec’s own noise"}


def bench_markdown(result: dict[str, Any], level: int = 1, image: str = "bench.png") -> str:
    """bench.md from bench.json's content: a heading (at `level`), a table per failure mode, the tasks that failed."""
    seeds = result["seeds"]
    hashes = "#" * level
    text = f"{hashes} sadgs bench synthetic ({seeds} seed{'s' if seeds > 1 else ''}, LERF-OVS on the held-out views, mean ± std)\n"
    for mode in result["failures"]:
        heading = SPEC_NOISE_HEADING.get(mode, mode)
        text += f"\n{hashes}# {heading}\n\n{summary_table(result['summary'][mode], result['variants'])}"
    if result["failed"]:
        text += f"\n{hashes}# Tasks that did not complete\n\n" + "".join(f"- **{n}**: {e}\n" for n, e in result["failed"].items())
    return text + f"\n![bench]({image})\n"


def paired_table(result: dict[str, Any], pairs: Sequence[tuple[str, str]], metric: str = "miou") -> str:
    """Per failure mode and (baseline, variant) pair: the variant's `metric` minus the baseline's on each seed, in
    points, and the smallest and largest of those differences; – where a seed lacks either cell."""
    seeds = sorted({seed for mode in result["failures"] for seed in result["per_seed"].get(mode, {})}, key=int)
    header = ["failure mode", "variant − baseline"] + [f"seed {s}" for s in seeds] + ["min", "max"]
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    for mode in result["failures"]:
        cells = result["per_seed"].get(mode, {})
        for base, variant in pairs:
            diffs = [None if base not in cells.get(s, {}) or variant not in cells.get(s, {})
                     or cells[s][base][metric] is None or cells[s][variant][metric] is None
                     else 100 * (cells[s][variant][metric] - cells[s][base][metric]) for s in seeds]
            known = [d for d in diffs if d is not None]
            shown = ["–" if d is None else f"{d:+.2f}" for d in diffs]
            shown += [f"{min(known):+.2f}", f"{max(known):+.2f}"] if known else ["–", "–"]
            lines.append("| " + " | ".join([SPEC_NOISE_HEADING.get(mode, mode), f"{variant} − {base}"] + shown) + " |")
    return "\n".join(lines) + "\n"


def results_page(result: dict[str, Any], title: str, intro: str, image: str,
                 pairs: Sequence[tuple[str, str]] = ()) -> str:
    """A docs/results page: the title, `intro` (what the reader is looking at), the command, commit and machine the
    bench recorded, the paired mIoU differences per seed for `pairs` (baseline, variant), then bench.md's tables
    one heading level down."""
    made = result.get("provenance")
    if not made:
        raise ValueError("bench.json has no provenance (written by an older sadgs bench): rerun the bench command")
    start, end = made["machine_start"], made["machine_end"]
    where = (f"at commit {made['commit'] or 'unknown (not a git checkout)'} on {start['cpu']}, {start['cores']} cores, "
             f"1-minute load {start['load_1min']} at the start and {end['load_1min']} at the end, "
             f"{made['seconds'] / 60:.0f} minutes in all")
    paired = (f"## mIoU differences per seed (points, held-out LERF-OVS)\n\n{paired_table(result, pairs)}\n"
              if pairs else "")
    return (f"# {title}\n\n{intro.strip()}\n\nWritten by `benchmarks/results_page.py` from the `bench.json` of\n\n"
            f"    {made['command']}\n\n{where}.\n\n" + paired + bench_markdown(result, level=2, image=image))


def plot_bench(path: Path, summary: dict[str, dict[str, dict]], variants: Sequence[str]) -> None:
    """Per failure mode: mIoU and localization per variant, and GSFL's fixed / broken shares (mean ± std over seeds)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from sadgs.io import write_figure

    modes = list(summary)
    fig, axes = plt.subplots(len(modes), 2, figsize=(16, 4.2 * len(modes)), squeeze=False)
    y = np.arange(len(variants))
    for row, mode in enumerate(modes):
        cells = summary[mode]

        def bars(ax, keys: Sequence[tuple[str, str, str]], title: str) -> None:
            height = 0.8 / len(keys)
            for i, (key, label, colour) in enumerate(keys):
                mean = [100 * (cells[v][key]["mean"] or 0.0) for v in variants]
                std = [100 * (cells[v][key]["std"] or 0.0) for v in variants]
                rows = y + (i - (len(keys) - 1) / 2) * height
                ax.barh(rows, mean, height, xerr=std, label=label, color=colour, capsize=3)
                for row_y, value, err, present in zip(rows, mean, std, (cells[v][key]["mean"] is not None for v in variants)):
                    if present:
                        ax.text(value + err, row_y, f"  {value:.2f}" if value < 1 else f"  {value:.1f}", va="center", fontsize=9)
            ax.set_yticks(y, variants, fontsize=11)
            ax.invert_yaxis()
            seeds = max(cells[v][key]["seeds"] for v in variants for key, _, _ in keys)
            ax.set_title(f"{mode}: {title}, {seeds} seed{'s' if seeds != 1 else ''}", fontsize=13)
            ax.grid(axis="x", alpha=0.3)
            ax.legend(fontsize=10, loc="lower right")

        bars(axes[row, 0], [("miou", "mIoU", "#1f77b4"), ("loc_acc", "localization", "#9ecae1")], "held-out LERF-OVS (%)")
        bars(axes[row, 1], [("gsfl_fixed_share", "fixed (% of wrong pixels)", "#2ca02c"),
                            ("gsfl_broken_share", "broken (% of right pixels)", "#d62728")], "GSFL vs ground truth (%)")
    fig.tight_layout()
    write_figure(path, fig, dpi=100)
