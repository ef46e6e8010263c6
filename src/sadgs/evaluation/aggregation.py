"""Headline aggregation: the two ways open-vocabulary papers average mIoU and localization.

A *query* is one labelled (frame, query text) pair: the unit every protocol scores (design/protocols.md
§1.5-1.6, §2.2). A number is then averaged in one of two ways:

- **query mean**: every query is one sample (Σ IoU / #queries, hits / #queries). This is what the peers'
  evaluation code computes for one scene (LangSplat `evaluate_iou_loc.py`: `sum(chosen_iou_all) /
  len(chosen_iou_all)`, `acc_num / total_bboxes`), so it is each protocol's own number for a run. Pooled
  over several scenes it is how some papers give their headline localization.
- **mean of group means**: each group (a scene, or a frame within a scene) counts once, whatever its number of
  queries. Over scenes this is the **scene mean**, the "mean" column of the papers' per-scene tables (the
  paper's). Within one scene it is the **frame mean**, which no peer reports; it is shown next to the query
  mean so that a difference between them is visible.

The two differ as soon as the groups have different numbers of queries.
"""

from __future__ import annotations

from typing import Optional, Sequence

QUERY_MEAN = "query mean"
SCENE_MEAN = "scene mean"
FRAME_MEAN = "frame mean"

NOTE = (f"*{QUERY_MEAN}*: every labelled (frame, query) pair is one sample, as the protocol's peers score a scene "
        f"(the protocol's own number); *{FRAME_MEAN}*: the mean of the per-frame means. Over several scenes, "
        f"`sadgs batch` gives the *{SCENE_MEAN}* (the papers' per-scene tables) and the {QUERY_MEAN} pooled over all scenes.")
"""The line under every protocol table that says what its columns average."""


def mean_of_means(means: Sequence[Optional[float]]) -> Optional[float]:
    """Mean over the groups that have a value, each counting once (scene mean, frame mean); None if none has."""
    present = [float(m) for m in means if m is not None]
    return sum(present) / len(present) if present else None


def pooled_mean(means: Sequence[Optional[float]], counts: Sequence[Optional[int]]) -> Optional[float]:
    """Query mean from per-group means and query counts: Σ mean·count / Σ count over the groups that have both
    (and at least one query); None if none has."""
    pairs = [(float(m), int(n)) for m, n in zip(means, counts) if m is not None and n]
    total = sum(n for _, n in pairs)
    return sum(m * n for m, n in pairs) / total if total else None
