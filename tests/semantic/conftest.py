"""Fixtures of the semantic tests: the MiniLM encoder (loaded once) and a tiny complete run folder."""

from __future__ import annotations

from pathlib import Path

import pytest
from helpers.semantic_tiny_run import make_tiny_run

from sadgs.config import TextEncoderConfig


@pytest.fixture(scope="session")
def minilm(tmp_path_factory):
    from sadgs.priors.text_encoders import get_text_encoder

    return get_text_encoder(TextEncoderConfig(), tmp_path_factory.mktemp("text_cache"))


@pytest.fixture
def tiny_run(tmp_path, minilm) -> Path:
    return make_tiny_run(tmp_path, minilm)
