"""Semantic consensus anchors (paper §SAD): one unit text-space vector per tracked object.

For object k with description embeddings z_kj: z̄_k = mean_j z_kj, keep description j when
cos(z_kj, z̄_k) > τ, a_k = normalize(Σ_kept z_kj). When every description of an object falls below τ
(no consensus at all) the anchor falls back to all of them, with a warning, and the saved record says so.

On disk (`RUN/priors/`): `anchors.json` (ids, names, kept and dropped descriptions with their cosines,
encoder, dim, τ, fallback ids) + `anchors.safetensors` (the K×D vectors, tensor "vectors").
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple, Sequence

import numpy as np

from sadgs.config import AnchorConfig
from sadgs.errors import SadgsError, input_error
from sadgs.io import atomic_path, read_json, write_figure, write_json

ANCHORS_FORMAT = "sadgs-anchors/1"


@dataclass
class Anchors:
    ids: list[int]
    """Track ids, sorted; row k of `vectors` is the anchor of `ids[k]`."""
    names: list[str]
    """Per anchor, the kept description closest to it: the object's readable name."""
    vectors: np.ndarray
    """(K, D) float32 unit anchors."""
    kept: dict[int, list[str]]
    dropped: dict[int, list[str]]
    encoder: str
    cosines: dict[int, dict[str, float]] = field(default_factory=dict)
    """Track id → text → cos(z, z̄): why a description was kept or dropped."""
    fallback: list[int] = field(default_factory=list)
    """Ids whose descriptions were all below τ, so all of them were used."""
    tau: float | None = None

    @property
    def dim(self) -> int:
        return int(self.vectors.shape[1])

    def index(self, track_id: int) -> int:
        return self.ids.index(track_id)


def unit_vector(x: np.ndarray) -> np.ndarray:
    """x / ‖x‖ as float32 (a zero vector stays zero): anchors, targets and directions in text space."""
    return (x / max(float(np.linalg.norm(x)), 1e-12)).astype(np.float32)


def build_anchors(descriptions: dict[int, list[dict[str, str]]], encoder, cfg: AnchorConfig) -> Anchors:
    """Consensus anchors from the descriptions file (`track id → [{"view", "text"}]`)."""
    if not descriptions:
        raise SadgsError("no descriptions: the descriptions file lists no tracks (rerun `sadgs priors`)")
    texts_by_id: dict[int, list[str]] = {}
    for track_id in sorted(descriptions):
        texts = [e["text"].strip() for e in descriptions[track_id]]
        if not texts:
            raise SadgsError(f"track {track_id} has no descriptions (describe it or remove it from the descriptions file)")
        if not all(texts):
            raise SadgsError(f"track {track_id} has an empty description (fix the descriptions file)")
        texts_by_id[track_id] = texts
    unique = sorted({t for texts in texts_by_id.values() for t in texts})
    table = dict(zip(unique, encoder.encode(unique)))

    anchors = Anchors(ids=[], names=[], vectors=np.zeros((0, encoder.dim), np.float32), kept={}, dropped={},
                      encoder=encoder.name, tau=cfg.tau)
    vectors = []
    for track_id, texts in texts_by_id.items():
        z = np.stack([table[t] for t in texts])
        cos = z @ unit_vector(z.mean(axis=0))
        keep = cos > cfg.tau
        if not keep.any():
            warnings.warn(
                f"track {track_id}: all {len(texts)} descriptions are below tau={cfg.tau} from their mean "
                f"(no consensus); using all of them",
                stacklevel=2,
            )
            anchors.fallback.append(track_id)
            keep[:] = True
        anchor = unit_vector(z[keep].sum(axis=0))
        kept_texts = [t for t, k in zip(texts, keep) if k]
        closest = int(np.argmax(z[keep] @ anchor))
        anchors.ids.append(track_id)
        anchors.names.append(kept_texts[closest])
        anchors.kept[track_id] = kept_texts
        anchors.dropped[track_id] = [t for t, k in zip(texts, keep) if not k]
        anchors.cosines[track_id] = {t: round(float(c), 4) for t, c in zip(texts, cos)}
        vectors.append(anchor)
    anchors.vectors = np.stack(vectors).astype(np.float32)
    return anchors


def save_anchors(anchors: Anchors, directory: Path | str) -> None:
    """Write `anchors.json` (readable record) and `anchors.safetensors` (vectors), each atomically."""
    from safetensors.numpy import save_file

    directory = Path(directory)

    def described(track_id: int, texts: Sequence[str]) -> list[dict]:
        cos = anchors.cosines.get(track_id, {})
        return [{"text": t, "cos": cos.get(t)} for t in texts]

    with atomic_path(directory / "anchors.safetensors") as tmp:
        save_file({"vectors": np.ascontiguousarray(anchors.vectors, dtype=np.float32)}, str(tmp))
    write_json(
        directory / "anchors.json",
        {
            "format": ANCHORS_FORMAT,
            "encoder": anchors.encoder,
            "dim": anchors.dim,
            "tau": anchors.tau,
            "ids": anchors.ids,
            "names": anchors.names,
            "fallback": anchors.fallback,
            "kept": {str(i): described(i, anchors.kept[i]) for i in anchors.ids},
            "dropped": {str(i): described(i, anchors.dropped[i]) for i in anchors.ids},
        },
    )


def load_anchors(directory: Path | str) -> Anchors:
    """Read what `save_anchors` wrote; a missing or inconsistent pair of files is a one-line error."""
    from safetensors import SafetensorError
    from safetensors.numpy import load_file

    directory = Path(directory)
    meta = read_json(directory / "anchors.json")
    vectors_path = directory / "anchors.safetensors"
    fix = "rerun `sadgs priors` to rebuild the anchors"
    if not isinstance(meta, dict) or meta.get("format") != ANCHORS_FORMAT:
        raise input_error(directory / "anchors.json", f"not an anchors file (expected format {ANCHORS_FORMAT})", fix)
    if not vectors_path.is_file():
        raise input_error(vectors_path, "anchor vectors not found", fix)
    try:
        vectors = load_file(str(vectors_path))["vectors"].astype(np.float32)
    except (SafetensorError, KeyError, OSError) as exc:
        raise input_error(vectors_path, f"corrupt anchor vectors ({exc})", fix) from None
    ids = [int(i) for i in meta["ids"]]
    if vectors.shape != (len(ids), int(meta["dim"])):
        raise input_error(vectors_path, f"shape {vectors.shape} does not match {len(ids)} anchors of dim {meta['dim']}", fix)

    def texts(section: str) -> dict[int, list[str]]:
        return {int(k): [e["text"] for e in v] for k, v in meta[section].items()}

    cosines: dict[int, dict[str, float]] = {}
    for section in ("kept", "dropped"):
        for k, entries in meta[section].items():
            cosines.setdefault(int(k), {}).update({e["text"]: e["cos"] for e in entries if e.get("cos") is not None})
    return Anchors(
        ids=ids, names=list(meta["names"]), vectors=vectors, kept=texts("kept"), dropped=texts("dropped"),
        encoder=str(meta["encoder"]), cosines=cosines, fallback=[int(i) for i in meta.get("fallback", [])],
        tau=meta.get("tau"),
    )


class ConsensusRow(NamedTuple):
    """What τ did to one object's anchor."""

    track: int
    name: str
    kept: int
    """Descriptions inside the consensus."""
    dropped: int
    """Descriptions τ left out."""


def consensus_rows(anchors: Anchors) -> list[ConsensusRow]:
    """One row per object, in the anchors' order."""
    return [ConsensusRow(i, name, len(anchors.kept[i]), len(anchors.dropped[i]))
            for i, name in zip(anchors.ids, anchors.names)]


def consensus_summary(anchors: Anchors) -> str:
    """One line: how many descriptions τ kept and dropped, and the objects that lost the most."""
    rows = consensus_rows(anchors)
    kept, dropped = sum(r.kept for r in rows), sum(r.dropped for r in rows)
    worst = sorted((r for r in rows if r.dropped), key=lambda r: (-r.dropped / (r.kept + r.dropped), r.track))[:3]
    line = f"anchors (τ = {anchors.tau}, {anchors.encoder}): {len(rows)} objects, {kept} descriptions kept, {dropped} dropped"
    if worst:
        line += "; most dropped: " + ", ".join(f"{name!r} {d} of {k + d}" for _, name, k, d in worst)
    if anchors.fallback:
        line += f"; {len(anchors.fallback)} without consensus (all descriptions used)"
    return line


def similar_pairs(anchors: Anchors, mark: float) -> list[tuple[int, int, float]]:
    """(id_a, id_b, cosine) for every pair of anchors with cosine > mark: the ambiguous objects."""
    sims = anchors.vectors @ anchors.vectors.T
    k = len(anchors.ids)
    return [(anchors.ids[r], anchors.ids[c], float(sims[r, c])) for r in range(k) for c in range(r + 1, k) if sims[r, c] > mark]


def plot_anchor_similarity(anchors: Anchors, path: Path | str, mark: float = 0.70) -> None:
    """Heatmap of the anchors' pairwise cosines; off-diagonal pairs above `mark` get a border (ambiguity)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    sims = anchors.vectors @ anchors.vectors.T
    k = len(anchors.ids)
    size = max(4.0, 0.45 * k + 2.5)
    fig, ax = plt.subplots(figsize=(size + 1.0, size))
    image = ax.imshow(sims, cmap="viridis", vmin=min(0.0, float(sims.min())), vmax=1.0)
    labels = [f"{i}: {n}" for i, n in zip(anchors.ids, anchors.names)]
    ax.set_xticks(range(k), labels, rotation=60, ha="right", fontsize=8)
    ax.set_yticks(range(k), labels, fontsize=8)
    pairs = similar_pairs(anchors, mark)
    for a, b, _ in pairs:
        r, c = anchors.index(a), anchors.index(b)
        for y, x in ((r, c), (c, r)):
            ax.add_patch(Rectangle((x - 0.5, y - 0.5), 1, 1, fill=False, edgecolor="red", linewidth=2))
    if k <= 20:
        for r in range(k):
            for c in range(k):
                ax.text(c, r, f"{sims[r, c]:.2f}", ha="center", va="center", fontsize=6, color="white" if sims[r, c] < 0.6 else "black")
    ax.set_title(f"anchor cosine similarity ({anchors.encoder}); {len(pairs)} pairs > {mark:.2f} boxed", fontsize=9)
    fig.colorbar(image, ax=ax, fraction=0.046, pad=0.04)
    fig.tight_layout()
    write_figure(path, fig, dpi=120)
