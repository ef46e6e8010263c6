"""The projection head φ, mapping rendered features into text space: the distilled field's learned MLP
(R^d → hidden → R^D with ReLU) or the lifted field's anchor mixture (π ∈ R^(K+1) → Σ_k π_k a_k, linear).

Saved as `head.safetensors` (weights) + `head.json` (kind, shape and the text encoder the anchors came from),
so that a query always uses the encoder the field was made against.
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

from sadgs.errors import input_error
from sadgs.io import atomic_path, read_json, write_json


class ProjectionHead(nn.Module):
    def __init__(self, feature_dim: int, hidden_dim: int, out_dim: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(feature_dim, hidden_dim)
        self.fc2 = nn.Linear(hidden_dim, out_dim)

    @property
    def feature_dim(self) -> int:
        return self.fc1.in_features

    @property
    def out_dim(self) -> int:
        return self.fc2.out_features

    def hidden(self, features: torch.Tensor) -> torch.Tensor:
        """ReLU(W1 f + b1): the part that the query fast path cannot fold away."""
        return torch.relu(self.fc1(features))

    def empty(self) -> torch.Tensor | None:
        """The feature a pixel that no Gaussian covers renders to: None, zero (what the field was trained with)."""
        return None

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.hidden(features))


class AnchorMixture(nn.Module):
    """φ of a lifted field (`sadgs.semantic.lift`): a Gaussian's feature, and a rendered pixel's, is a weight per
    object and for the background, and φ(π) = Σ_k π_k a_k, the mixture of their text vectors (rows of
    `vectors`, (K+1, D)). Linear: `hidden` is the identity, so a query folds φ into K+1 numbers."""

    def __init__(self, vectors: torch.Tensor) -> None:
        super().__init__()
        self.fc2 = nn.Linear(vectors.shape[0], vectors.shape[1])
        with torch.no_grad():
            self.fc2.weight.copy_(vectors.T)
            self.fc2.bias.zero_()
        self.requires_grad_(False)

    @property
    def feature_dim(self) -> int:
        return self.fc2.in_features

    @property
    def out_dim(self) -> int:
        return self.fc2.out_features

    def hidden(self, features: torch.Tensor) -> torch.Tensor:
        return features

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.fc2(features)

    def empty(self) -> torch.Tensor:
        """The feature a pixel that no Gaussian covers renders to: all background (the last row), so what light
        passes through every Gaussian counts as background."""
        pi = torch.zeros(self.feature_dim, device=self.fc2.weight.device)
        pi[-1] = 1.0
        return pi


Head = ProjectionHead | AnchorMixture
"""Either φ: what a query, an export or the viewer decodes a field with."""


def save_head(head: Head, directory: Path | str, encoder: str) -> None:
    from safetensors.torch import save_file

    directory = Path(directory)
    with atomic_path(directory / "head.safetensors") as tmp:
        save_file({k: v.detach().cpu().contiguous() for k, v in head.state_dict().items()}, str(tmp))
    meta = {"kind": "anchor-mixture" if isinstance(head, AnchorMixture) else "mlp", "feature_dim": head.feature_dim,
            "out_dim": head.out_dim, "encoder": encoder}
    if isinstance(head, ProjectionHead):
        meta["hidden_dim"] = head.fc1.out_features
    write_json(directory / "head.json", meta)


def load_head(directory: Path | str) -> tuple[Head, str]:
    """Load φ and the name of its text encoder from a `semantic/` folder."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    directory = Path(directory)
    meta = read_json(directory / "head.json")
    weights_path = directory / "head.safetensors"
    if not weights_path.is_file():
        raise input_error(weights_path, "projection head weights not found", "rerun `sadgs semantic`")
    kind = meta.get("kind", "mlp")  # heads written before the lifted field are MLPs
    if kind == "anchor-mixture":
        head: Head = AnchorMixture(torch.zeros(int(meta["feature_dim"]), int(meta["out_dim"])))
    elif kind == "mlp":
        head = ProjectionHead(int(meta["feature_dim"]), int(meta["hidden_dim"]), int(meta["out_dim"]))
    else:
        raise input_error(directory / "head.json", f"unknown head kind {kind!r}", "rerun `sadgs semantic` with this sadgs")
    try:
        head.load_state_dict(load_file(str(weights_path)))
    except (SafetensorError, RuntimeError, OSError) as exc:
        raise input_error(weights_path, f"corrupt projection head ({exc})", "rerun `sadgs semantic`") from None
    return head, str(meta["encoder"])
