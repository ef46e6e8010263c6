"""Tiny randomly initialised SAM2 and SAM checkpoints, built from the packages' own configs and saved the way
the releases are, so the real loading code runs in seconds and nothing is downloaded."""

from __future__ import annotations

from pathlib import Path

TINY_SAM2_CONFIG = "configs/sam2.1/sam2.1_hiera_t.yaml"
TINY_SAM_WIDTH = 32
"""Image-encoder width of the tiny SAM (the released ViT-H has 1280)."""


def save_tiny_sam2(path: Path) -> Path:
    """SAM2 hiera-tiny with random weights, saved as a release checkpoint ({"model": state dict})."""
    import torch
    from sam2.build_sam import build_sam2

    torch.manual_seed(0)
    model = build_sam2(TINY_SAM2_CONFIG, None, device="cpu")
    torch.save({"model": model.state_dict()}, path)
    return path


def tiny_sam():
    """The original SAM's architecture at a 32-d, one-block image encoder, randomly initialised."""
    import torch
    from segment_anything.build_sam import _build_sam

    torch.manual_seed(0)
    return _build_sam(
        encoder_embed_dim=TINY_SAM_WIDTH, encoder_depth=1, encoder_num_heads=1, encoder_global_attn_indexes=[0], checkpoint=None
    ).eval()


def save_one_block_vit_b_sam(path: Path) -> Path:
    """The original SAM at ViT-B's width (768) with one encoder block: the shape checks of a release
    ViT-B checkpoint hold, at a twentieth of its size."""
    import torch
    from segment_anything.build_sam import _build_sam

    torch.manual_seed(0)
    model = _build_sam(encoder_embed_dim=768, encoder_depth=1, encoder_num_heads=1, encoder_global_attn_indexes=[0], checkpoint=None)
    torch.save(model.state_dict(), path)
    return path
