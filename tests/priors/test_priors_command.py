"""`sadgs priors` end to end: imported tracks + hand-written descriptions → masks, descriptions, anchors;
bad input leaves the stage not complete."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image
from priors_scenes import free_port, gg_masks, small_capture
from test_priors_describers import FakeVLM

from sadgs.cli import main
from sadgs.priors.formats import read_descriptions, read_track_mask, write_descriptions
from sadgs.run_folder import RunFolder


def sadgs(*args) -> int:
    with pytest.raises(SystemExit) as exit_:
        main([str(a) for a in args])
    return exit_.value.code


@pytest.fixture()
def small_scene(tmp_path):
    return small_capture(tmp_path / "scene")


def error_lines(captured: str) -> list[str]:
    """The CLI's error lines (stderr also carries the progress bars)."""
    return [line for line in captured.replace("\r", "\n").splitlines() if "error" in line]


def test_unreachable_vlm_is_one_line_before_any_work(small_scene, tmp_path, capsys):
    url = f"http://127.0.0.1:{free_port()}/v1"
    code = sadgs(
        "priors", small_scene, "--out", tmp_path / "run", "--priors.masks", "import-gg", "--priors.describer", f"openai:{url}",
    )
    errors = error_lines(capsys.readouterr().err)
    assert code == 2 and len(errors) == 1 and f"{url}/models: no answer" in errors[0] and "start the server" in errors[0]
    assert not (tmp_path / "run" / "manifest.json").exists()


def test_a_vlm_that_stops_answering_fails_the_stage_and_writes_no_descriptions(small_scene, tmp_path, capsys):
    run_dir = tmp_path / "run"
    with FakeVLM([("status", 500)] * 2) as server:
        code = sadgs(
            "priors", small_scene, "--out", run_dir, "--preset", "demo", "--priors.masks", "import-gg",
            "--priors.describer", f"openai:{server.url}",
            "--priors.vlm-model", "m", "--priors.max-retries", "1", "--priors.backoff-s", "0.01", "--priors.timeout-s", "0.5",
        )
    errors = error_lines(capsys.readouterr().err)
    assert code == 2 and len(errors) == 1 and "no answer after 2 attempts" in errors[0]
    assert RunFolder(run_dir).stage_status("priors") == "failed"
    assert not (run_dir / "priors" / "descriptions.json").exists()
    assert not RunFolder(run_dir).is_complete("priors")


def test_ctrl_c_while_describing_leaves_the_stage_interrupted_and_a_rerun_continues(small_scene, tmp_path, capsys):
    """Ctrl-C (a real SIGINT, sent while the client waits for the third answer): nothing is marked complete,
    nothing half-written is left, and the rerun asks only what was not answered yet."""
    run_dir = tmp_path / "run"
    args = [
        "priors", small_scene, "--out", run_dir, "--preset", "demo", "--priors.masks", "import-gg", "--priors.vlm-model", "m",
        "--priors.views-per-track", "3", "--priors.min-view-pixels", "4", "--priors.timeout-s", "5",
    ]
    with FakeVLM([("text", "wooden bird"), ("text", "a bird"), ("interrupt", 1.0)]) as server:
        assert sadgs(*args, "--priors.describer", f"openai:{server.url}") == 130
        run = RunFolder(run_dir)
        assert run.stage_status("priors") == "interrupted" and not run.is_complete("priors")
        assert not (run_dir / "priors" / "descriptions.json").exists()
        assert len(list((run_dir / "priors" / "vlm_cache").glob("*.json"))) == 2
        assert not [p for p in run_dir.rglob("*") if ".tmp" in p.name]
        server.script = [("text", "carved bird")] + [("text", "table")] * 3
        assert sadgs(*args, "--priors.describer", f"openai:{server.url}") == 0
        assert len(server.chat_requests) == 3 + 4  # the interrupted request, then the four still unanswered
    assert "sadgs: interrupted" in capsys.readouterr().err
    assert run.is_complete("priors")
    metrics = run.manifest()["stages"]["priors"]["metrics"]
    assert metrics["vlm_cached"] == 2 and metrics["vlm_requests"] == 4 and metrics["device"] == "cpu"
    assert [e["text"] for e in read_descriptions(run_dir / "priors" / "descriptions.json")[3]] == ["wooden bird", "a bird", "carved bird"]


def test_default_specs_take_the_captures_own_masks_and_descriptions(small_scene, tmp_path):
    write_descriptions(small_scene / "descriptions.json", {3: [{"view": "001.png", "text": "bird"}], 8: [{"view": "001.png", "text": "table"}]})
    run_dir = tmp_path / "run"
    assert sadgs("priors", small_scene, "--preset", "offline", "--out", run_dir) == 0
    recorded = RunFolder(run_dir).load_config().priors
    assert recorded.masks == f"import-gg:{small_scene.resolve() / 'object_mask'}"
    assert recorded.describer == f"file:{small_scene.resolve() / 'descriptions.json'}"


def test_default_specs_on_a_capture_without_masks_or_descriptions_say_what_to_pass(tmp_path, capsys):
    bare = small_capture(tmp_path / "bare")
    code = sadgs("priors", bare, "--preset", "offline", "--out", tmp_path / "run")
    errors = error_lines(capsys.readouterr().err)
    assert code == 2 and len(errors) == 1
    assert "no descriptions.json in the capture" in errors[0] and "--priors.describer qwen3-vl:<model dir>" in errors[0]
    for mask in (bare / "object_mask").iterdir():
        mask.unlink()
    (bare / "object_mask").rmdir()
    code = sadgs("priors", bare, "--preset", "offline", "--out", tmp_path / "run")
    errors = error_lines(capsys.readouterr().err)
    assert code == 2 and len(errors) == 1 and str(bare.resolve()) in errors[0]
    assert "no tracked masks in the capture (object_mask/ or Annotations/)" in errors[0] and "--priors.masks sam2:<checkpoint.pt>" in errors[0]
    assert not (tmp_path / "run" / "manifest.json").exists()


def test_missing_checkpoint_is_one_line_before_any_work(small_scene, tmp_path, capsys):
    write_descriptions(small_scene / "descriptions.json", {3: [{"view": "001.png", "text": "bird"}]})
    code = sadgs("priors", small_scene, "--preset", "offline", "--out", tmp_path / "run", "--priors.masks", "sam2:/nope/sam2.1_hiera_large.pt")
    errors = error_lines(capsys.readouterr().err)
    assert code == 2 and len(errors) == 1 and "/nope/sam2.1_hiera_large.pt" in errors[0] and "download" in errors[0]
    assert not (tmp_path / "run" / "manifest.json").exists()
    code = sadgs(
        "priors", small_scene, "--out", tmp_path / "run",
        "--priors.masks", f"import-gg:{small_scene / 'object_mask'}", "--priors.describer", f"qwen3-vl:{tmp_path}",
    )
    assert code == 2 and "no Qwen3-VL weights" in capsys.readouterr().err
    assert not (tmp_path / "run" / "manifest.json").exists()


def test_bare_specs_use_the_scene_folder(small_scene, tmp_path):
    write_descriptions(small_scene / "descriptions.json", {3: [{"view": "001.png", "text": "bird"}], 8: [{"view": "001.png", "text": "table"}]})
    run_dir = tmp_path / "run"
    assert sadgs("priors", small_scene, "--preset", "offline", "--out", run_dir, "--priors.masks", "import-gg", "--priors.describer", "file") == 0
    recorded = RunFolder(run_dir).load_config().priors
    assert recorded.masks == f"import-gg:{small_scene / 'object_mask'}"
    assert recorded.describer == f"file:{small_scene / 'descriptions.json'}"
    assert sorted(read_descriptions(run_dir / "priors" / "descriptions.json")) == [3, 8]


def test_descriptions_for_unknown_tracks_are_rejected_before_any_work(small_scene, tmp_path, capsys):
    hand = tmp_path / "hand.json"
    write_descriptions(hand, {42: [{"view": "000.png", "text": "cat"}]})
    code = sadgs(
        "priors", small_scene, "--out", tmp_path / "run",
        "--priors.masks", f"import-gg:{small_scene / 'object_mask'}", "--priors.describer", f"file:{hand}",
    )
    errors = error_lines(capsys.readouterr().err)
    assert code == 2 and len(errors) == 1
    assert f"{hand}: describes track ids [42] that the masks in {small_scene.resolve() / 'object_mask'} do not contain" in errors[0]
    assert not (tmp_path / "run" / "manifest.json").exists()  # refused before the stage started


@pytest.mark.shared
def test_smoke_bird_with_imported_tracks_and_hand_descriptions(shared_data, tmp_path, capsys):
    bird = shared_data / "bird"
    stems = [p.stem for p in sorted((bird / "images").glob("*.jpg"))]
    masks = tmp_path / "object_mask"
    gg_masks(masks, stems, (272, 480), {3: (0.3, 0.35, 0.7, 0.7), 8: (0.0, 0.8, 1.0, 1.0)})  # half resolution
    hand = tmp_path / "descriptions.json"
    write_descriptions(
        hand,
        {
            3: [{"view": "001.jpg", "text": t} for t in ("wooden bird", "carved bird", "bird figurine", "red mug")],
            8: [{"view": "001.jpg", "text": t} for t in ("table", "wooden table", "table top")],
        },
    )
    run_dir = tmp_path / "run"
    code = sadgs(
        "priors", bird, "--out", run_dir, "--preset", "demo", "--data.downscale", "8",
        "--priors.masks", f"import-gg:{masks}", "--priors.describer", f"file:{hand}",
    )
    assert code == 0
    assert "resized with nearest-neighbour" in capsys.readouterr().err  # the masks are half the training size
    run = RunFolder(run_dir)
    assert run.is_complete("priors")
    written = sorted((run_dir / "priors" / "masks").glob("*.png"))
    assert 150 < len(written) < 184  # the training views only (every 8th image is held out)
    with Image.open(written[0]) as img:
        assert img.mode.startswith("I;16") and img.size == (68, 120)
    ids = read_track_mask(written[0])
    assert set(np.unique(ids)) == {0, 3, 8}
    assert read_descriptions(run_dir / "priors" / "descriptions.json")[3][0]["text"] == "wooden bird"
    anchors = json.loads((run_dir / "priors" / "anchors.json").read_text())
    assert anchors["ids"] == [3, 8]
    assert (run_dir / "priors" / "anchor_similarity.png").stat().st_size > 1000
    assert (run_dir / "priors" / "tracks_preview.png").stat().st_size > 1000
    metrics = run.manifest()["stages"]["priors"]["metrics"]
    assert metrics["tracks"] == 2 and metrics["described_tracks"] == 2


def test_openai_descriptions_through_the_stage_and_a_free_rerun(small_scene, tmp_path):
    run_dir = tmp_path / "run"
    args = [
        "priors", small_scene, "--out", run_dir, "--preset", "demo",
        "--priors.masks", f"import-gg:{small_scene / 'object_mask'}", "--priors.vlm-model", "m",
        "--priors.views-per-track", "3", "--priors.min-view-pixels", "4", "--priors.timeout-s", "5",
    ]
    with FakeVLM([("text", "Wooden bird."), ("text", "a bird"), ("text", "I cannot tell what this is")] + [("text", "table")] * 3) as server:
        assert sadgs(*args, "--priors.describer", f"openai:{server.url}") == 0
        assert len(server.chat_requests) == 6
        assert sadgs(*args, "--priors.describer", f"openai:{server.url}") == 0
        assert len(server.chat_requests) == 6  # every answer came from the cache
    descriptions = read_descriptions(run_dir / "priors" / "descriptions.json")
    assert [e["text"] for e in descriptions[3]] == ["wooden bird", "a bird"]
    assert [e["text"] for e in descriptions[8]] == ["table"] * 3
    log = json.loads((run_dir / "priors" / "descriptions_log.json").read_text())
    assert [r["rejected"] for r in log["rejected"]] == ["not a noun phrase"]
    metrics = RunFolder(run_dir).manifest()["stages"]["priors"]["metrics"]
    assert metrics["vlm_requests"] == 0 and metrics["vlm_cached"] == 6 and metrics["rejected_answers"] == 1
