"""Consensus anchors: the paper's rule on known vectors, on MiniLM phrases, fallback, save/load, figure."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from sadgs.config import AnchorConfig
from sadgs.errors import SadgsError
from sadgs.priors.anchors import (
    build_anchors,
    consensus_rows,
    consensus_summary,
    load_anchors,
    plot_anchor_similarity,
    save_anchors,
    similar_pairs,
)


class TableEncoder:
    """Fixed unit vectors per text: makes the expected anchors computable by hand."""

    name = "table"

    def __init__(self, table: dict[str, list[float]]) -> None:
        self.table = {t: np.asarray(v, np.float32) / np.linalg.norm(v) for t, v in table.items()}
        self.dim = len(next(iter(table.values())))

    def encode(self, texts):
        return np.stack([self.table[t] for t in texts])


def _desc(*texts: str) -> list[dict[str, str]]:
    return [{"view": f"v{i}.png", "text": t} for i, t in enumerate(texts)]


def test_rule_on_known_vectors() -> None:
    encoder = TableEncoder({"a": [1, 0, 0], "a2": [0.9, 0.1, 0], "b": [0, 1, 0], "c": [0, 0, 1], "c2": [0.1, 0, 1]})
    anchors = build_anchors({2: _desc("a", "a2", "a", "b"), 5: _desc("c", "c2")}, encoder, AnchorConfig(tau=0.8))
    assert anchors.ids == [2, 5]
    z = encoder.encode(["a", "a2", "a", "b"])
    mean = z.mean(0) / np.linalg.norm(z.mean(0))
    cos = z @ mean
    assert cos[3] < 0.8 < cos[:3].min()  # "b" is the outlier
    expected = z[:3].sum(0) / np.linalg.norm(z[:3].sum(0))
    np.testing.assert_allclose(anchors.vectors[0], expected, atol=1e-6)
    assert anchors.kept[2] == ["a", "a2", "a"] and anchors.dropped[2] == ["b"]
    assert anchors.names[0] == "a" and anchors.dropped[5] == []
    assert anchors.cosines[2]["b"] == pytest.approx(cos[3], abs=1e-4)
    np.testing.assert_allclose(np.linalg.norm(anchors.vectors, axis=1), 1, atol=1e-6)
    assert anchors.fallback == [] and anchors.encoder == "table"


def test_consensus_counts_say_what_tau_did_per_object() -> None:
    encoder = TableEncoder({"a": [1, 0, 0], "a2": [0.9, 0.1, 0], "b": [0, 1, 0], "c": [0, 0, 1], "c2": [0.1, 0, 1]})
    anchors = build_anchors({2: _desc("a", "a2", "a", "b"), 5: _desc("c", "c2")}, encoder, AnchorConfig(tau=0.8))
    assert consensus_rows(anchors) == [(2, "a", 3, 1), (5, "c2", 2, 0)]  # the name: the kept text nearest the anchor
    assert consensus_summary(anchors) == "anchors (τ = 0.8, table): 2 objects, 5 descriptions kept, 1 dropped; most dropped: 'a' 1 of 4"


def test_no_consensus_falls_back_to_all_with_warning(tmp_path: Path) -> None:
    encoder = TableEncoder({"x": [1, 0, 0], "y": [0, 1, 0], "z": [0, 0, 1]})
    with pytest.warns(UserWarning, match="track 3: all 3 descriptions are below tau"):
        anchors = build_anchors({3: _desc("x", "y", "z")}, encoder, AnchorConfig(tau=0.8))
    assert anchors.fallback == [3] and anchors.kept[3] == ["x", "y", "z"] and anchors.dropped[3] == []
    np.testing.assert_allclose(anchors.vectors[0], np.ones(3) / np.sqrt(3), atol=1e-6)
    save_anchors(anchors, tmp_path)
    assert load_anchors(tmp_path).fallback == [3]


def test_minilm_drops_neighbour_and_background(minilm_encoder, tmp_path: Path) -> None:
    descriptions = {
        1: _desc("red apple", "a red apple", "shiny red apple", "apple", "red fruit", "small red apple", "ripe apple",
                 "an apple", "coffee mug", "table"),
        2: _desc("coffee mug", "white mug", "ceramic mug", "mug", "white coffee mug", "a coffee cup", "porcelain mug",
                 "cup", "red apple", "wall"),
    }
    anchors = build_anchors(descriptions, minilm_encoder, AnchorConfig())
    assert anchors.dropped == {1: ["coffee mug", "table"], 2: ["red apple", "wall"]}
    assert anchors.names[0] in {"red apple", "a red apple"} and "mug" in anchors.names[1]
    apple, mug = minilm_encoder.encode(["red apple", "coffee mug"])
    assert anchors.vectors[0] @ apple > anchors.vectors[0] @ mug
    assert anchors.vectors[1] @ mug > anchors.vectors[1] @ apple
    save_anchors(anchors, tmp_path)
    loaded = load_anchors(tmp_path)
    np.testing.assert_array_equal(loaded.vectors, anchors.vectors)
    assert (loaded.ids, loaded.names, loaded.kept, loaded.dropped, loaded.encoder, loaded.tau) == (
        anchors.ids, anchors.names, anchors.kept, anchors.dropped, "minilm", 0.70)
    assert loaded.cosines[1]["table"] == anchors.cosines[1]["table"] < 0.7


def test_similar_pairs_and_figure(tmp_path: Path) -> None:
    encoder = TableEncoder({"a": [1, 0, 0], "b": [0.8, 0.6, 0], "c": [0, 0, 1]})
    anchors = build_anchors({1: _desc("a"), 2: _desc("b"), 3: _desc("c")}, encoder, AnchorConfig())
    assert [(a, b) for a, b, _ in similar_pairs(anchors, 0.70)] == [(1, 2)]
    assert similar_pairs(anchors, 0.85) == []
    path = tmp_path / "anchor_similarity.png"
    plot_anchor_similarity(anchors, path, mark=0.70)
    with Image.open(path) as img:
        assert img.format == "PNG" and img.size[0] > 200


@pytest.mark.parametrize(
    "descriptions, message",
    [({}, "no descriptions"), ({4: []}, "track 4 has no descriptions"), ({4: _desc("ok", "  ")}, "track 4 has an empty description")],
)
def test_bad_descriptions(descriptions, message: str) -> None:
    encoder = TableEncoder({"ok": [1, 0]})
    with pytest.raises(SadgsError, match=message):
        build_anchors(descriptions, encoder, AnchorConfig())


def test_load_errors(tmp_path: Path) -> None:
    with pytest.raises(SadgsError, match="anchors.json: file not found"):
        load_anchors(tmp_path)
    encoder = TableEncoder({"a": [1, 0]})
    save_anchors(build_anchors({1: _desc("a")}, encoder, AnchorConfig()), tmp_path)
    (tmp_path / "anchors.safetensors").write_bytes(b"junk")
    with pytest.raises(SadgsError, match="corrupt anchor vectors"):
        load_anchors(tmp_path)
    (tmp_path / "anchors.safetensors").unlink()
    with pytest.raises(SadgsError, match="anchor vectors not found"):
        load_anchors(tmp_path)


def test_anchor_tau_benchmark_measures_tau_on_your_own_descriptions(tmp_path: Path) -> None:
    import json
    import subprocess
    import sys

    from sadgs.priors.formats import write_descriptions

    script = Path(__file__).resolve().parents[2] / "benchmarks" / "anchor_tau.py"
    path = tmp_path / "descriptions.json"
    write_descriptions(path, {1: _desc("red mug", "a red cup", "red coffee mug"), 2: _desc("green bottle", "a glass bottle")})
    result = subprocess.run([sys.executable, str(script), "--descriptions", str(path)], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    report = json.loads(result.stdout)
    assert report["objects"] == str(path) and report["encoder"] == "minilm"
    kept = [row["your_descriptions_kept_as_given"] for row in report["sweep"]]
    assert kept == sorted(kept, reverse=True) and 0 < kept[0] <= 1  # a higher τ never keeps more
    write_descriptions(path, {1: _desc("red mug")})
    alone = subprocess.run([sys.executable, str(script), "--descriptions", str(path)], capture_output=True, text=True, timeout=300)
    assert alone.returncode != 0 and "needs descriptions of at least 2 tracks" in alone.stderr
