"""Shared fixtures. Tests that need the real captures in ../shared/data skip when it is absent."""

from __future__ import annotations

import signal
from pathlib import Path

import pytest
import yaml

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


@pytest.fixture(scope="module")
def toy_scene_reentry() -> bool:
    """Whether `toy_scene`'s simulated tracker keeps the default spec's re-entry failure; a test module that
    wants it off overrides this fixture."""
    return True


@pytest.fixture(scope="module")
def toy_scene(tmp_path_factory, toy_scene_reentry) -> Path:
    """A `sadgs synth` capture at 40×30, 10 views, 400 sparse points: images, sparse points, its own tracker
    masks (object_mask/) and descriptions.json. One per test module."""
    from sadgs.synthetic import DEFAULT_SPEC, generate_scene, load_spec

    root = tmp_path_factory.mktemp("toy_scene")
    spec = yaml.safe_load(Path(DEFAULT_SPEC).read_text())
    spec["image"].update(width=40, height=30, supersample=1)
    spec["orbit"]["views"] = 10
    spec["sparse"]["points"] = 400
    if not toy_scene_reentry:
        spec.setdefault("tracker", {}).setdefault("reentry", {})["enabled"] = False
    spec_path = root / "toy.yaml"
    spec_path.write_text(yaml.safe_dump(spec))
    generate_scene(load_spec(spec_path), 0, root / "scene", spec_path=spec_path, overwrite=True, progress=False)
    return root / "scene"
