"""Relevancy: the paper's formula, its stable form, and the folded fast path against the full path."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from sadgs.query.relevancy import FoldedQuery, localize, localize_3d, relevancy, relevancy_full, segment
from sadgs.semantic.head import ProjectionHead


def _unit(x: np.ndarray) -> np.ndarray:
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def _paper_formula(f: np.ndarray, q: np.ndarray, c: np.ndarray, T: float) -> np.ndarray:
    """min_i exp(f·q/T) / (exp(f·q/T) + exp(f·c_i/T)), literally, in float64."""
    f = _unit(f.astype(np.float64))
    eq = np.exp(f @ q / T)[..., None]
    ec = np.exp(f @ c.T / T)
    return (eq / (eq + ec)).min(-1)


def test_matches_paper_formula_and_is_stable() -> None:
    rng = np.random.default_rng(0)
    f = rng.normal(size=(7, 5, 32)) * 3.0  # not unit: relevancy normalises
    q, c = _unit(rng.normal(size=32)), _unit(rng.normal(size=(4, 32)))
    rel = relevancy(f.astype(np.float32), q, c, 0.1)
    assert isinstance(rel, np.ndarray) and rel.shape == (7, 5)
    np.testing.assert_allclose(rel, _paper_formula(f, q, c, 0.1), atol=1e-5)
    tiny = relevancy(torch.tensor(f, dtype=torch.float32), torch.tensor(q), torch.tensor(c), 1e-4)
    assert torch.isfinite(tiny).all() and ((tiny >= 0) & (tiny <= 1)).all()
    # the feature equal to the query is maximally relevant, one equal to a canonical phrase is below 0.5
    assert relevancy(q[None], q, c, 0.1)[0] > 0.5 > relevancy(c[:1], q, c, 0.1)[0]


@pytest.fixture
def head_and_text():
    torch.manual_seed(0)
    head = ProjectionHead(16, 128, 512)
    rng = np.random.default_rng(1)
    queries = _unit(rng.normal(size=(3, 512))).astype(np.float32)
    canonical = _unit(rng.normal(size=(4, 512))).astype(np.float32)
    return head, queries, canonical


@pytest.mark.parametrize("temperature", [0.1, 0.02])
def test_fast_path_equals_full_path(head_and_text, temperature: float) -> None:
    head, queries, canonical = head_and_text
    features = torch.randn(9, 11, 16) * 2.0
    full = relevancy_full(head, features, queries[0], canonical, temperature)
    fast = FoldedQuery(head, queries[0], canonical, temperature)(features)
    assert fast.shape == full.shape == (9, 11)
    torch.testing.assert_close(fast, full, atol=2e-5, rtol=1e-4)
    assert ((full > 0.01) & (full < 0.99)).float().mean() > 0.5  # mostly unsaturated: the comparison is not trivial
    several = FoldedQuery(head, queries, canonical, temperature)(features)
    assert several.shape == (3, 9, 11)
    for k in range(3):
        torch.testing.assert_close(several[k], relevancy_full(head, features, queries[k], canonical, temperature), atol=2e-5, rtol=1e-4)


def test_fast_path_chunks_and_dimension_check(head_and_text) -> None:
    head, queries, canonical = head_and_text
    features = torch.randn(1000, 16)
    whole = FoldedQuery(head, queries[1], canonical, 0.1)(features)
    chunked = FoldedQuery(head, queries[1], canonical, 0.1, chunk=97)
    torch.testing.assert_close(chunked(features), whole)
    known = chunked.query_independent(features)
    torch.testing.assert_close(chunked.decode_with(features, known)[0], whole, atol=2e-5, rtol=1e-4)
    torch.testing.assert_close(relevancy_full(head, features, queries[1], canonical, 0.1, chunk=97), whole, atol=2e-5, rtol=1e-4)
    with pytest.raises(ValueError, match="384-d but the head projects to 512-d"):
        FoldedQuery(head, np.ones(384, np.float32), canonical, 0.1)


def test_segment_and_localize() -> None:
    rel = np.zeros((4, 6), np.float32)
    rel[2, 5] = 0.9
    rel[1, 1] = 0.6
    assert localize(rel) == (2, 5) and localize(torch.from_numpy(rel)) == (2, 5)
    np.testing.assert_array_equal(segment(rel, 0.5), rel > 0.5)
    means = np.arange(12, dtype=np.float32).reshape(4, 3)
    np.testing.assert_array_equal(localize_3d(np.array([0.1, 0.7, 0.3, 0.2]), means), [3, 4, 5])


def test_query_independent_part_gives_the_same_relevancy_for_every_query():
    """The viewer's fast path: 1/‖φ‖ and the canonical dots once, then one hidden layer and one dot per query."""
    import torch

    from sadgs.query.relevancy import FoldedQuery
    from sadgs.semantic.head import ProjectionHead

    torch.manual_seed(0)
    head = ProjectionHead(16, 128, 32)
    features = torch.randn(5000, 16)
    canonical = torch.nn.functional.normalize(torch.randn(4, 32), dim=-1)
    first = FoldedQuery(head, torch.nn.functional.normalize(torch.randn(32), dim=0), canonical, 0.1)
    known = first.query_independent(features)
    for temperature in (0.1, 1.0):
        several = FoldedQuery(head, torch.nn.functional.normalize(torch.randn(3, 32), dim=-1), canonical, temperature)
        assert known.serves(several)
        torch.testing.assert_close(several.decode_with(features, known), several(features), rtol=1e-5, atol=1e-6)
    other = FoldedQuery(head, torch.randn(32), torch.randn(4, 32), 0.1)
    assert not known.serves(other)
