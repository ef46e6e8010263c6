"""`ViewerSession` on a real demo run: the run's config, per-Gaussian queries through the folded fast path,
objects from anchors.json, clicks, export into RUN/exports, the 2D panel, and RGB-only runs."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from sadgs.errors import SadgsError
from sadgs.gaussians.ply import load_ply
from sadgs.pipeline.demo import DEMO_QUERIES
from sadgs.query.field import SemanticField
from sadgs.run_folder import RunFolder
from sadgs.runtime import start_runtime
from sadgs.viewer.cameras import browser_camera, pose, vertical_fov
from sadgs.viewer.session import ViewerSession

QUERY = DEMO_QUERIES[0]


def test_a_query_is_the_fields_per_gaussian_relevancy_with_the_runs_settings(session, demo_run):
    cfg = RunFolder(demo_run).load_config()
    assert session.semantic and session.banner is None
    assert session.threshold == cfg.query.relevancy_threshold == 0.6  # the demo preset's, from config.json
    field = SemanticField.open(demo_run, cfg, session.runtime)
    expected = field.gaussian_relevancy(field.folded([QUERY]))[0].numpy()
    result = session.query(f"  {QUERY} ")
    np.testing.assert_allclose(session.relevancy, expected, atol=1e-6)
    assert result.label == QUERY and result.total == len(field.gaussians)
    assert result.matched == int(((expected > 0.6) & session.visible).sum())
    assert result.best_index == int(np.argmax(expected))
    np.testing.assert_allclose(result.best_position, session.splats.centers[result.best_index], atol=1e-6)
    recorded = json.loads((RunFolder(demo_run).query_dir(QUERY) / "query.json").read_text())["gaussian"]
    assert recorded["relevancy"] == pytest.approx(result.best_relevancy, abs=1e-4)  # what `sadgs query` found
    assert f"of {result.total} Gaussians above 0.60" in result.markdown()


def test_the_threshold_and_colouring_reuse_the_decoded_relevancy(session):
    session.query(QUERY)
    decoded = session.relevancy
    low = session.set_threshold(0.0)
    assert session.relevancy is decoded and low.matched == int(session.visible.sum())
    high = session.set_threshold(1.0)
    assert high.matched == 0
    rgbs, opacities = session.colours()
    np.testing.assert_array_equal(rgbs, session.splats.rgbs)  # nothing matches: every colour is the scene's
    session.set_mode("relevancy")
    rgbs, _ = session.colours()
    assert not np.array_equal(rgbs, session.splats.rgbs)
    session.set_mode("matches")
    with pytest.raises(SadgsError, match="relevancy lies in"):
        session.set_threshold(1.5)
    with pytest.raises(SadgsError, match="colour mode"):
        session.set_mode("glow")


def test_empty_and_long_queries_are_refused(session):
    with pytest.raises(SadgsError, match="empty query"):
        session.query("   ")
    with pytest.raises(SadgsError, match="at most 200"):
        session.query("a" * 201)


def test_objects_come_from_anchors_json_and_highlight_their_anchor(session, demo_run):
    meta = json.loads((demo_run / "priors" / "anchors.json").read_text())
    assert [o.name for o in session.objects] == meta["names"]
    assert [list(o.kept) for o in session.objects] == [[e["text"] for e in meta["kept"][str(i)]] for i in meta["ids"]]
    result = session.highlight_object(0)
    assert result.label == meta["names"][0]
    assert session.relevancy.shape == (len(session.splats),)
    with pytest.raises(SadgsError, match="objects in priors/anchors.json"):
        session.highlight_object(len(session.objects))


def test_a_click_names_the_gaussian_it_hits(session):
    session.query(QUERY)
    index = int(np.flatnonzero(session.visible)[0])
    target = session.splats.centers[index].astype(np.float64)
    origin = target + np.array([0.0, 0.0, 50.0])  # from high above, straight down onto it
    hit, text = session.describe_pick(origin, target - origin)
    assert hit is not None
    assert text.startswith(f"Gaussian {hit} at") and f"to *{QUERY}*" in text
    nothing, text = session.describe_pick(origin, np.array([0.0, 0.0, 1.0]))
    assert nothing is None and text == "no Gaussian under the cursor"


def test_export_writes_the_selection_into_run_exports(session, demo_run):
    session.clear()
    with pytest.raises(SadgsError, match="nothing to export"):
        session.export_selection()
    session.query(QUERY)
    # the toy run trains 40 semantic iterations: its relevancy barely leaves 0.5, so cut at its upper decile
    threshold = float(np.floor(np.quantile(session.relevancy[session.visible], 0.9) * 100) / 100)
    session.set_threshold(threshold)
    path, count = session.export_selection()
    assert path == demo_run / "exports" / f"red_mug_{threshold:.2f}.ply"
    exported = load_ply(path)
    assert 0 < count == len(exported) < int(session.visible.sum()) and exported.features is None
    # the same Gaussians as `sadgs export` with the threshold masks at that threshold
    cli_out = demo_run / "exports" / "cli.ply"
    result = subprocess.run([str(Path(sys.executable).with_name("sadgs")), "export", str(demo_run), "--queries", QUERY,
                             "--out", str(cli_out), "--query.relevancy-threshold", str(threshold),
                             "--query.extract-masks", "threshold"], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    np.testing.assert_array_equal(load_ply(cli_out).means.numpy(), exported.means.numpy())
    session.set_threshold(1.0)
    with pytest.raises(SadgsError, match="lower the threshold"):
        session.export_selection()


def test_the_2d_panel_renders_rgb_beside_relevancy(session):
    camera = session.cameras[0]
    wxyz, position = pose(camera)
    view = browser_camera(wxyz, position, vertical_fov(camera), camera.width / camera.height, 96)
    session.clear()
    image, caption = session.render_view(view)
    assert image.shape == (72, 96, 3) and caption == "RGB (no query)" and image.max() > 0
    session.query(QUERY)
    image, caption = session.render_view(view)
    assert image.shape == (72, 96 * 2 + 4, 3) and f"relevancy to *{QUERY}*" in caption
    assert session.runtime.backend in caption


def test_a_run_without_a_semantic_stage_opens_rgb_only(rgb_only_run, demo_run, tmp_path):
    rgb_run = tmp_path / "rgb"
    shutil.copytree(rgb_only_run, rgb_run)
    cfg = RunFolder(rgb_run).load_config()
    session = ViewerSession.open(rgb_run, cfg, start_runtime(cfg.runtime))
    assert not session.semantic and "RGB only" in session.banner and "sadgs semantic" in session.banner
    assert len(session.splats) == len(load_ply(demo_run / "geometry" / "point_cloud.ply"))
    with pytest.raises(SadgsError, match="RGB only"):
        session.query(QUERY)
    index = int(np.flatnonzero(session.visible)[0])
    target = session.splats.centers[index].astype(np.float64)
    hit, text = session.describe_pick(target + [0, 0, 50.0], [0, 0, -1.0])
    assert hit is not None and "anchor" not in text
    (rgb_run / "manifest.json").write_text(json.dumps({"data": str(demo_run / "scene"), "stages": {}}))
    with pytest.raises(SadgsError, match="no trained Gaussians to show"):
        ViewerSession.open(rgb_run, cfg, start_runtime(cfg.runtime))
