"""Shared fixtures. Tests that need the real captures in ../shared/data skip when it is absent."""

from __future__ import annotations

import signal
from pathlib import Path

import pytest

# A shell that starts pytest in the background without job control (`cmd &` in a script, nohup) makes it
# ignore SIGINT, and an ignored signal stays ignored in every process it starts: the Ctrl-C tests would then
# send an interrupt nobody receives. Python's own handler is reset to the default in each child at exec.
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = next(
    (parent / "shared" / "data" for parent in REPO.parents if (parent / "shared" / "data").is_dir()),
    REPO.parent / "shared" / "data",
)
"""The nearest `shared/data` above the checkout (../shared from a clone, ../../shared from a worktree)."""


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """Path to ../shared/data (bird, fern, fox), or skip the test."""
    if not SHARED_DATA.is_dir():
        pytest.skip("../shared/data is absent")
    return SHARED_DATA


@pytest.fixture(scope="session")
def minilm_encoder():
    """The default text encoder, loaded once per test session (about 6 s)."""
    from sadgs.config import TextEncoderConfig
    from sadgs.priors.text_encoders import get_text_encoder

    return get_text_encoder(TextEncoderConfig(name="minilm"), None)
