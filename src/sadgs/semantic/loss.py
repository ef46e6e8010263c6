"""The Semantic Anchor Distillation loss (paper §SAD, Eq. L_sad).

    L_sad = 1/|Ω| Σ_{(u,v)∈Ω} ( ‖F̂_uv − a_M(u,v)‖₂ + ½ (1 − cos(F̂_uv, a_M(u,v))) )

with uniform pixel weights (the full SAD-GS model does not weight by the consistency score).
The caller gathers the foreground pixels Ω and their targets; this function only does the arithmetic.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def sad_loss(projected: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """Mean over the P foreground pixels of the L2 distance plus half the cosine distance.

    projected: (P, D) φ(F) at the foreground pixels; targets: (P, D) the anchor (or per-view target) of
    each pixel's label. With no foreground pixel the loss is an exact zero that still carries a graph,
    so a view without objects simply contributes no gradient.
    """
    if projected.shape != targets.shape:
        raise ValueError(f"projected {tuple(projected.shape)} and targets {tuple(targets.shape)} differ in shape")
    if projected.shape[0] == 0:
        return projected.sum() * 0.0
    l2 = torch.linalg.vector_norm(projected - targets, dim=-1)
    cosine = F.cosine_similarity(projected, targets, dim=-1, eps=1e-8)
    return (l2 + 0.5 * (1.0 - cosine)).mean()
