"""One small demo run for every viewer test, made by the real pipeline (synthetic scene → geometry → priors →
semantic → query → eval) at toy settings: 64×48 pixels, 10 views, a few iterations."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import yaml

from sadgs.config import PipelineConfig, demo_preset
from sadgs.pipeline.demo import DEMO_QUERIES

QUERY = DEMO_QUERIES[0]
"""The query the demo run answers (its embedding is then in the run's text cache): "red mug"."""


def toy_config() -> PipelineConfig:
    cfg = demo_preset()
    return dataclasses.replace(
        cfg,
        geometry=dataclasses.replace(cfg.geometry, iterations=20),
        semantic=dataclasses.replace(cfg.semantic, iterations=40),
    )


@pytest.fixture(scope="session")
def demo_run(tmp_path_factory) -> Path:
    """A complete demo run (semantic stage included) in a temporary folder."""
    from sadgs.pipeline.demo import run_demo
    from sadgs.synthetic import DEFAULT_SPEC

    spec = yaml.safe_load(Path(DEFAULT_SPEC).read_text())
    spec["image"].update(width=64, height=48, supersample=1)
    spec["orbit"]["views"] = 10
    spec["sparse"]["points"] = 1500
    spec.setdefault("tracker", {}).setdefault("reentry", {})["enabled"] = False  # 10 views: nothing leaves and returns
    root = tmp_path_factory.mktemp("viewer")
    spec_path = root / "toy.yaml"
    spec_path.write_text(yaml.safe_dump(spec))
    out = root / "demo"
    run_demo(out, toy_config(), spec=spec_path, seed=0, queries=(QUERY,), progress=False)
    return out


@pytest.fixture(scope="session")
def rgb_only_run(demo_run, tmp_path_factory) -> Path:
    """The demo run without its semantic stage (and what came after): a run the viewer opens RGB-only."""
    import shutil

    out = tmp_path_factory.mktemp("viewer_rgb") / "run"
    shutil.copytree(demo_run, out, ignore=shutil.ignore_patterns("semantic", "query", "eval", "exports", "scene"))
    return out


@pytest.fixture(scope="session")
def viewer_session(demo_run):
    """One session on the demo run for every viewer test (its text encoder loads once)."""
    from sadgs.run_folder import RunFolder
    from sadgs.runtime import start_runtime
    from sadgs.viewer.session import ViewerSession

    cfg = RunFolder(demo_run).load_config()
    return ViewerSession.open(demo_run, cfg, start_runtime(cfg.runtime))


@pytest.fixture
def session(viewer_session):
    """The shared session as it opens: no query, the run's threshold, matches highlighted."""
    viewer_session.clear()
    viewer_session.set_threshold(viewer_session.cfg.query.relevancy_threshold)
    viewer_session.set_mode("matches")
    return viewer_session
