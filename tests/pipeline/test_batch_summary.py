"""summary.json/md and the mIoU chart of `sadgs batch`, from scene records with known numbers."""

from __future__ import annotations

import json

import pytest
from PIL import Image

from sadgs.pipeline.batch_summary import scene_record, write_summary


def numbers(miou: float, psnr: float, queries: int | None = 4, loc_acc: float | None = None, **stages: float) -> dict:
    return {"stages": stages, "geometry": {"psnr": psnr},
            "semantic": {"miou": miou, "loc_acc": miou / 2 if loc_acc is None else loc_acc, "queries": queries}}


def test_summary_means_over_complete_scenes_and_lists_errors(tmp_path):
    scenes = {
        "a": scene_record("complete", numbers=numbers(0.5, 20.0, geometry=10.0, priors=2.0, **{"eval-lerf-ovs": 1.0}), attempts=1),
        "b": scene_record("complete", numbers=numbers(0.7, 24.0, geometry=30.0), attempts=2),
        "c": scene_record("failed", error="scenes[2] (c): data /x: scene folder not found (fix its data path in the manifest)"),
        "d": scene_record("interrupted", attempts=1),
    }
    summary = write_summary(tmp_path, tmp_path / "suite.yaml", scenes)
    assert json.loads((tmp_path / "summary.json").read_text()) == summary
    assert summary["scenes"]["a"] == {"status": "complete", "error": None, "miou": 0.5, "loc_acc": 0.25, "queries": 4,
                                           "psnr": 20.0, "seconds": 13.0,
                                           "stages": {"geometry": 10.0, "priors": 2.0, "eval-lerf-ovs": 1.0},
                                           "attempts": 1, "skipped": False, "run": None}
    mean = summary["mean"]
    assert mean["miou"] == pytest.approx(0.6) and mean["loc_acc"] == pytest.approx(0.3) and mean["psnr"] == pytest.approx(22.0)
    assert mean["seconds"] == pytest.approx(21.5) and (mean["complete"], mean["failed"]) == (2, 1)
    table = (tmp_path / "summary.md").read_text()
    assert "| a | complete | 50.0 | 25.0 | 4 | 20.00 | 10.0 | 2.0 | – | – | 1.0 | 13.0 |" in table
    assert "| **scene mean** | 2 complete | 60.0 | 30.0 | 8 | 22.00 |" in table
    assert "| **query mean** | 2 scenes | 60.0 | 30.0 | 8 |" in table  # equal query counts: the two means agree
    assert "- **c** (failed, 0 attempts): scenes[2] (c): data /x: scene folder not found" in table
    assert "| d | interrupted | – | – | – |" in table and "![per-scene mIoU](summary_miou.png)" in table
    chart = Image.open(tmp_path / "summary_miou.png")
    assert chart.size[0] >= 800 and chart.size[1] >= 600


def test_scene_mean_and_query_mean_differ_when_scenes_have_different_query_counts(tmp_path):
    scenes = {
        "ramen": scene_record("complete", numbers=numbers(0.5, 20.0, queries=10, loc_acc=0.8)),
        "teatime": scene_record("complete", numbers=numbers(0.8, 22.0, queries=30, loc_acc=0.4)),
    }
    headline = write_summary(tmp_path, tmp_path / "suite.yaml", scenes)["headline"]
    # scene mean: (0.5 + 0.8) / 2, (0.8 + 0.4) / 2; query mean: (0.5·10 + 0.8·30) / 40, (0.8·10 + 0.4·30) / 40
    assert headline["scene_mean"] == {"miou": pytest.approx(0.65), "loc_acc": pytest.approx(0.6), "scenes": 2, "queries": 40}
    assert headline["query_mean"] == {"miou": pytest.approx(0.725), "loc_acc": pytest.approx(0.5), "scenes": 2, "queries": 40}
    table = (tmp_path / "summary.md").read_text()
    assert "| ramen | complete | 50.0 | 80.0 | 10 |" in table and "| teatime | complete | 80.0 | 40.0 | 30 |" in table
    assert "| **scene mean** | 2 complete | 65.0 | 60.0 | 40 | 21.00 |" in table
    assert "| **query mean** | 2 scenes | 72.5 | 50.0 | 40 |" in table
    assert "the **scene mean** counts each scene once (the papers' per-scene tables)" in table
    assert "the **query mean** counts each query once, pooled over all scenes" in table


def test_query_count_from_an_older_report_json_and_scenes_without_one(tmp_path):
    old = {"semantic": {"miou": 0.5, "loc_acc": 0.5, "protocol": "lerf-ovs"}, "eval": {"lerf-ovs": {"pairs": 30}}}
    assert scene_record("complete", numbers=old)["queries"] == 30
    unknown = scene_record("complete", numbers=numbers(0.9, 20.0, queries=None))
    assert unknown["queries"] is None
    scenes = {"old": scene_record("complete", numbers=old), "unknown": unknown}
    headline = write_summary(tmp_path, tmp_path / "suite.yaml", scenes)["headline"]
    assert headline["scene_mean"]["miou"] == pytest.approx(0.7) and headline["scene_mean"]["scenes"] == 2
    assert headline["query_mean"] == {"miou": 0.5, "loc_acc": 0.5, "scenes": 1, "queries": 30}  # only the scene it can pool
