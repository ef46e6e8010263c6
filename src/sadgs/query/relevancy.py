"""Query relevancy (paper §Querying, LangSplat's rule) and its fast path through the projection head.

r = min_i exp(f·q/T) / (exp(f·q/T) + exp(f·c_i/T)) with f L2-normalised, q the query embedding and c_i the
canonical phrases (object, things, stuff, texture). Each pairwise softmax equals sigmoid((f·q − f·c_i)/T),
and sigmoid is increasing, so r = sigmoid((f·q − max_i f·c_i)/T): no exponentials overflow.

Fast path. With φ(F) = W2 h + b2 and h = ReLU(W1 F + b1), relevancy only needs the five dot products
φ·e = h·(W2ᵀe) + b2·e and the norm ‖φ‖² = hᵀ(W2ᵀW2)h + 2(W2ᵀb2)·h + ‖b2‖². Folding W2 into the five
vectors and the norm into a 128×128 quadratic form replaces the 128→D layer (D = 512 for CLIP) per pixel.

Scene-aware relevancy (`--decoding.relevancy scene`). Each query splits the run's anchors into those it
names and its negatives (`scene_negatives`, from text similarities alone); a pixel must beat the canonical
phrases on the query and look more like a named object than like any other:
r = sigmoid(min(f·q − max_i f·c_i, max_{k named} f·a_k − max_{k negative} f·a_k)/T). With no negative it
is LangSplat's rule; with no named anchor (a query like no object of the scene) r = 0 everywhere.
"""

from __future__ import annotations

from dataclasses import dataclass

from typing import Optional, Union

import numpy as np
import torch

from sadgs.semantic.head import Head

ArrayLike = Union[np.ndarray, torch.Tensor]

CHUNK = 1 << 14
"""Pixels or Gaussians decoded at once. 16k rows of φ's 128-d hidden layer (8 MB) stay in the CPU's cache between
the hidden layer and the dots that read it; at 64k rows (32 MB) the pass is memory-bound and a viewer query over
1M Gaussians took 5× as long (`benchmarks/viewer.py`)."""


def _as_tensor(x: ArrayLike, like: torch.Tensor | None = None) -> torch.Tensor:
    t = torch.as_tensor(x)
    if like is not None:
        t = t.to(device=like.device)
    return t.float()


def _margin_to_relevancy(query_dot: torch.Tensor, canonical_dots: torch.Tensor, scale: torch.Tensor | float) -> torch.Tensor:
    """sigmoid((f·q − max_i f·c_i)/T), the stable form of the min over pairwise softmaxes."""
    return torch.sigmoid((query_dot - canonical_dots.max(dim=-1).values) * scale)


def _scene_margin_relevancy(q_dots: torch.Tensor, contrast_dots: torch.Tensor, n_canonical: int,
                            named: Optional[torch.Tensor], scale: torch.Tensor) -> torch.Tensor:
    """(Q, n) relevancy from the query dots (n, Q) and the contrast dots (n, C + K) = [canonical | anchors].

    Without `named` (canonical mode) this is LangSplat's rule. With `named` (Q, K), the anchors each query
    names, the margin is also capped by the pixel's margin of its nearest named anchor over its nearest
    other one: min(f·q − max_i f·c_i, max_{k named} f·a_k − max_{k not named} f·a_k)."""
    canonical = _margin_to_relevancy(q_dots, contrast_dots[:, None, :n_canonical], scale[:, None]).T
    if named is None:
        return canonical
    anchors = contrast_dots[:, None, n_canonical:]  # (n, 1, K)
    nearest_named = anchors.masked_fill(~named[None], float("-inf")).max(dim=-1).values  # (n, Q)
    nearest_other = anchors.masked_fill(named[None], float("-inf")).max(dim=-1).values
    objects = torch.sigmoid((nearest_named - nearest_other) * scale[:, None]).T
    return torch.minimum(canonical, objects)


def anchor_similarity_stats(anchors: np.ndarray) -> tuple[float, float]:
    """(μ, σ): the mean and standard deviation of the cosines between distinct anchors, the encoder's similarity
    spread between the scene's objects."""
    anchors = np.asarray(anchors, np.float64)
    cos = anchors @ anchors.T
    off = cos[~np.eye(len(anchors), dtype=bool)]
    return float(off.mean()), float(off.std())


def scene_negatives(queries: np.ndarray, anchors: np.ndarray, margin_scale: float) -> np.ndarray:
    """(Q, K) bool: which anchors each query does not name in the scene-aware mode (its negatives).

    With s_k = q·a_k (unit text embeddings), s* = max_k s_k, μ and σ the mean and standard deviation of the
    cosines between distinct anchors: when s* ≤ μ + σ the query is no more like any object of the scene
    than two different objects are like each other, so it names none of them and every anchor is a
    negative (its relevancy is 0 everywhere); otherwise the negatives are the anchors
    with s_k < s* − margin_scale·σ, those it matches clearly worse than its best one.
    """
    queries = np.atleast_2d(np.asarray(queries, np.float64))
    anchors = np.asarray(anchors, np.float64)
    if len(anchors) == 0:
        return np.zeros((len(queries), 0), dtype=bool)
    sims = queries @ anchors.T
    best = sims.max(axis=1, keepdims=True)
    if len(anchors) < 2:
        return np.zeros(sims.shape, dtype=bool)
    mean, spread = anchor_similarity_stats(anchors)
    names_none = best <= mean + spread
    return (sims < best - margin_scale * spread) | names_none


def relevancy(features: ArrayLike, query: ArrayLike, canonical: ArrayLike, temperature: float) -> ArrayLike:
    """Relevancy of projected features (..., D) to one query (D,) against canonical phrases (C, D).

    Features are L2-normalised here; `query` and `canonical` are expected to be unit text embeddings.
    Returns the same type as `features` (numpy in → numpy out), shape (...).
    """
    is_numpy = isinstance(features, np.ndarray)
    f = _as_tensor(features)
    q = _as_tensor(query, f)
    c = _as_tensor(canonical, f)
    f = f / f.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    out = _margin_to_relevancy(f @ q, f @ c.T, 1.0 / temperature)
    return out.cpu().numpy() if is_numpy else out


@torch.no_grad()
def relevancy_full(head: Head, features: ArrayLike, query: ArrayLike, canonical: ArrayLike, temperature: float,
                   chunk: int = CHUNK) -> torch.Tensor:
    """Reference path: φ(F) to D dims, then `relevancy`. Features (..., d) → (...), decoded `chunk` rows at a time."""
    param = next(head.parameters())
    f = _as_tensor(features, param)
    flat = f.reshape(-1, f.shape[-1])
    q, c = _as_tensor(query, param), _as_tensor(canonical, param)
    out = torch.cat([relevancy(head(flat[i : i + chunk]), q, c, temperature) for i in range(0, len(flat), chunk)])
    return out.reshape(f.shape[:-1])


@dataclass(frozen=True)
class QueryIndependent:
    """Per feature row: 1/‖φ(f)‖ and the dots of φ(f) with the contrast vectors (before normalisation): the
    canonical phrases, then in the scene-aware mode the anchors."""

    inverse_norm: torch.Tensor
    canonical_dots: torch.Tensor
    canonical: torch.Tensor
    """The contrast vectors these dots were made with (another set needs new dots)."""

    def serves(self, folded: "FoldedQuery") -> bool:
        return self.canonical.shape == folded.canonical.shape and torch.equal(self.canonical, folded.canonical)


class FoldedQuery:
    """φ's last layer folded into the query and canonical vectors, and the norm into a quadratic form.

    `queries` may be one embedding (D,) or several (Q, D); calling the object on features (..., d) returns
    relevancy (...) for one query or (Q, ...) for several, sharing h and the norm between queries.
    With `anchors` (K, D) and `named` (Q, K) bool, the scene-aware rule of the module docstring; the
    anchors' dots are query-independent like the canonical phrases'.
    """

    def __init__(self, head: Head, queries: ArrayLike, canonical: ArrayLike, temperature: float,
                 anchors: Optional[ArrayLike] = None, named: Optional[ArrayLike] = None, chunk: int = CHUNK) -> None:
        param = next(head.parameters())
        self.chunk = chunk
        q = _as_tensor(queries, param)
        self.single = q.ndim == 1
        q = q.reshape(-1, q.shape[-1])
        self.n_canonical = int(_as_tensor(canonical).shape[0])
        self.named = None
        if anchors is not None:
            a = _as_tensor(anchors, param).reshape(-1, q.shape[-1])
            self.named = torch.as_tensor(np.asarray(named), dtype=torch.bool, device=param.device).reshape(q.shape[0], a.shape[0])
            canonical = torch.cat([_as_tensor(canonical, param), a])
        c = _as_tensor(canonical, param)
        if q.shape[-1] != head.out_dim or c.shape[-1] != head.out_dim:
            raise ValueError(f"text embeddings are {q.shape[-1]}-d but the head projects to {head.out_dim}-d")
        with torch.no_grad():
            w2, b2 = head.fc2.weight.detach().float(), head.fc2.bias.detach().float()  # (D, H), (D,)
            vectors = torch.cat([q, c])  # (Q + C, D)
            self.folded = (vectors @ w2).T.contiguous()  # (H, Q + C): W2ᵀe per vector
            self.offsets = vectors @ b2  # (Q + C,): b2·e
            self.gram = (w2.T @ w2).contiguous()  # (H, H)
            self.linear = 2.0 * (w2.T @ b2)  # (H,)
            self.constant = float(b2 @ b2)
        self.head = head
        self.canonical = c.detach().clone()
        self.n_queries = q.shape[0]
        self.temperature = temperature

    @torch.no_grad()
    def _decode(self, flat: torch.Tensor) -> torch.Tensor:
        h = self.head.hidden(flat)  # (n, H)
        dots = torch.addmm(self.offsets, h, self.folded)  # (n, Q + C)
        scale = self._inverse_norm(h) / self.temperature  # normalising f divides every dot by ‖φ‖
        q_dots, c_dots = dots[:, : self.n_queries], dots[:, self.n_queries :]
        return _scene_margin_relevancy(q_dots, c_dots, self.n_canonical, self.named, scale)  # (Q, n)

    def _inverse_norm(self, h: torch.Tensor) -> torch.Tensor:
        norm2 = ((h @ self.gram) * h).sum(-1) + h @ self.linear + self.constant
        return norm2.clamp_min(1e-24).rsqrt()

    @torch.no_grad()
    def query_independent(self, features: torch.Tensor) -> "QueryIndependent":
        """What does not depend on the query text for a fixed set of features: 1/‖φ(f)‖ (the 128×128
        quadratic form, most of the work) and the canonical phrases' dots. Many queries over the same
        Gaussians (the viewer) then cost one hidden layer and one dot each."""
        inverse_norms, canonical = [], []
        for i in range(0, len(features), self.chunk):
            h = self.head.hidden(features[i : i + self.chunk])
            inverse_norms.append(self._inverse_norm(h))
            canonical.append(torch.addmm(self.offsets[self.n_queries :], h, self.folded[:, self.n_queries :]))
        return QueryIndependent(torch.cat(inverse_norms), torch.cat(canonical), self.canonical)

    @torch.no_grad()
    def decode_with(self, features: torch.Tensor, known: "QueryIndependent") -> torch.Tensor:
        """(Q, n) relevancy of the same features as `query_independent` saw, with its canonical phrases."""
        out = []
        for i in range(0, len(features), self.chunk):
            h = self.head.hidden(features[i : i + self.chunk])
            q_dots = torch.addmm(self.offsets[: self.n_queries], h, self.folded[:, : self.n_queries])
            scale = known.inverse_norm[i : i + self.chunk] / self.temperature
            out.append(_scene_margin_relevancy(q_dots, known.canonical_dots[i : i + self.chunk], self.n_canonical, self.named, scale))
        return torch.cat(out, dim=1)

    def __call__(self, features: ArrayLike) -> torch.Tensor:
        param = self.folded
        f = _as_tensor(features, param)
        flat = f.reshape(-1, f.shape[-1])
        out = torch.cat([self._decode(flat[i : i + self.chunk]) for i in range(0, len(flat), self.chunk)], dim=1)
        out = out.reshape(self.n_queries, *f.shape[:-1])
        return out[0] if self.single else out


def segment(rel: ArrayLike, threshold: float) -> ArrayLike:
    """The query's mask: relevancy above the threshold (pixels or Gaussians)."""
    return rel > threshold


def localize(rel: ArrayLike) -> tuple[int, int]:
    """(row, col) of the most relevant pixel of an H×W map (the protocol smooths before calling this)."""
    rel_np = rel.detach().cpu().numpy() if isinstance(rel, torch.Tensor) else np.asarray(rel)
    row, col = np.unravel_index(int(np.argmax(rel_np)), rel_np.shape)
    return int(row), int(col)


def localize_3d(gaussian_rel: ArrayLike, means: ArrayLike) -> np.ndarray:
    """3D position of the most relevant Gaussian (paper §Querying, 3D localization)."""
    rel_np = gaussian_rel.detach().cpu().numpy() if isinstance(gaussian_rel, torch.Tensor) else np.asarray(gaussian_rel)
    means_np = means.detach().cpu().numpy() if isinstance(means, torch.Tensor) else np.asarray(means)
    return means_np[int(np.argmax(rel_np))].astype(np.float64)
