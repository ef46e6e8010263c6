"""Checkpoints shared by the priors tests (built once per session)."""

from __future__ import annotations

import pytest
from tiny_models import save_one_block_vit_b_sam, save_tiny_sam2


@pytest.fixture(scope="session")
def tiny_sam2_checkpoint(tmp_path_factory):
    """A random SAM2 hiera-tiny named like the release file, so its config is inferred from the name."""
    pytest.importorskip("sam2")
    return save_tiny_sam2(tmp_path_factory.mktemp("sam2") / "sam2.1_hiera_tiny.pt")


@pytest.fixture(scope="session")
def vit_b_sam_checkpoint(tmp_path_factory):
    """A random one-block SAM ViT-B, named like the release file."""
    pytest.importorskip("segment_anything")
    return save_one_block_vit_b_sam(tmp_path_factory.mktemp("sam") / "sam_vit_b_01ec64.pth")
