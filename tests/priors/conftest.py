"""Checkpoints shared by the priors tests (built once per session)."""

from __future__ import annotations

import pytest
from tiny_models import save_tiny_sam2


@pytest.fixture(scope="session")
def tiny_sam2_checkpoint(tmp_path_factory):
    """A random SAM2 hiera-tiny named like the release file, so its config is inferred from the name."""
    pytest.importorskip("sam2")
    return save_tiny_sam2(tmp_path_factory.mktemp("sam2") / "sam2.1_hiera_tiny.pt")
