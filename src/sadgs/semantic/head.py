"""The projection head φ: R^d → R^D (d → hidden → D with ReLU), mapping rendered features into text space.

Saved as `head.safetensors` (weights) + `head.json` (shape and the text encoder the anchors came from),
so that a query always uses the encoder the field was trained against.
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

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.hidden(features))


def save_head(head: ProjectionHead, directory: Path | str, encoder: str) -> None:
    from safetensors.torch import save_file

    directory = Path(directory)
    with atomic_path(directory / "head.safetensors") as tmp:
        save_file({k: v.detach().cpu().contiguous() for k, v in head.state_dict().items()}, str(tmp))
    write_json(
        directory / "head.json",
        {"feature_dim": head.feature_dim, "hidden_dim": head.fc1.out_features, "out_dim": head.out_dim, "encoder": encoder},
    )


def load_head(directory: Path | str) -> tuple[ProjectionHead, str]:
    """Load φ and the name of its text encoder from a `semantic/` folder."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    directory = Path(directory)
    meta = read_json(directory / "head.json")
    weights_path = directory / "head.safetensors"
    if not weights_path.is_file():
        raise input_error(weights_path, "projection head weights not found", "rerun `sadgs semantic`")
    head = ProjectionHead(int(meta["feature_dim"]), int(meta["hidden_dim"]), int(meta["out_dim"]))
    try:
        head.load_state_dict(load_file(str(weights_path)))
    except (SafetensorError, RuntimeError, OSError) as exc:
        raise input_error(weights_path, f"corrupt projection head ({exc})", "rerun `sadgs semantic`") from None
    return head, str(meta["encoder"])
