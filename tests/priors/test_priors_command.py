"""`sadgs priors` end to end: imported tracks + hand-written descriptions → masks, descriptions, anchors;
bad input leaves the stage not complete."""

from __future__ import annotations

import importlib.util
import json
import socket
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from sadgs.cli import main
from sadgs.priors.formats import read_descriptions, read_track_mask, write_descriptions
from sadgs.runs import RunFolder

_spec = importlib.util.spec_from_file_location("priors_scene_builders", Path(__file__).parents[1] / "scene" / "scene_builders.py")
scene_builders = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(scene_builders)


def gg_masks(folder: Path, stems, size, boxes):
    """Gaussian Grouping-style 8-bit masks: each id a fixed box (fractions of the image) in every view."""
    folder.mkdir(parents=True, exist_ok=True)
    w, h = size
    for stem in stems:
        ids = np.zeros((h, w), dtype=np.uint8)
        for track_id, (x0, y0, x1, y1) in boxes.items():
            ids[int(y0 * h) : int(y1 * h), int(x0 * w) : int(x1 * w)] = track_id
        Image.fromarray(ids).save(folder / f"{stem}.png")


def sadgs(*args) -> int:
    with pytest.raises(SystemExit) as exit_:
        main([str(a) for a in args])
    return exit_.value.code


@pytest.fixture()
def small_scene(tmp_path):
    root = scene_builders.pinhole_colmap_scene(tmp_path / "scene", n=6, size=(32, 24))
    gg_masks(root / "object_mask", [f"{i:03d}" for i in range(6)], (32, 24), {3: (0.1, 0.1, 0.5, 0.6), 8: (0.6, 0.5, 0.9, 0.9)})
    return root


def error_lines(captured: str) -> list[str]:
    """The CLI's error lines (stderr also carries the progress bars)."""
    return [line for line in captured.replace("\r", "\n").splitlines() if "error" in line]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_unreachable_vlm_fails_the_stage_and_writes_no_descriptions(small_scene, tmp_path, capsys):
    run_dir = tmp_path / "run"
    code = sadgs(
        "priors", small_scene, "--out", run_dir, "--preset", "demo",
        "--priors.masks", f"import-gg:{small_scene / 'object_mask'}",
        "--priors.describer", f"openai:http://127.0.0.1:{free_port()}/v1",
        "--priors.vlm-model", "m", "--priors.max-retries", "1", "--priors.backoff-s", "0.01", "--priors.timeout-s", "0.5",
    )
    errors = error_lines(capsys.readouterr().err)
    assert code == 2 and len(errors) == 1 and "no answer after 2 attempts" in errors[0]
    assert RunFolder(run_dir).stage_status("priors") == "failed"
    assert not (run_dir / "priors" / "descriptions.json").exists()
    assert not RunFolder(run_dir).is_complete("priors")


def test_missing_checkpoint_is_one_line_before_any_work(small_scene, tmp_path, capsys):
    code = sadgs("priors", small_scene, "--out", tmp_path / "run", "--priors.masks", "sam2:/nope/sam2.1_hiera_large.pt")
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
    assert sadgs("priors", small_scene, "--out", run_dir, "--priors.masks", "import-gg", "--priors.describer", "file") == 0
    recorded = RunFolder(run_dir).load_config().priors
    assert recorded.masks == f"import-gg:{small_scene / 'object_mask'}"
    assert recorded.describer == f"file:{small_scene / 'descriptions.json'}"
    assert sorted(read_descriptions(run_dir / "priors" / "descriptions.json")) == [3, 8]


def test_descriptions_for_unknown_tracks_are_rejected(small_scene, tmp_path, capsys):
    hand = tmp_path / "hand.json"
    write_descriptions(hand, {42: [{"view": "000.png", "text": "cat"}]})
    code = sadgs(
        "priors", small_scene, "--out", tmp_path / "run",
        "--priors.masks", f"import-gg:{small_scene / 'object_mask'}", "--priors.describer", f"file:{hand}",
    )
    assert code == 2 and "do not contain" in capsys.readouterr().err
    assert RunFolder(tmp_path / "run").stage_status("priors") == "failed"


@pytest.mark.shared
def test_smoke_bird_with_imported_tracks_and_hand_descriptions(shared_data, tmp_path):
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
    with pytest.warns(UserWarning, match="resized with nearest-neighbour"):
        code = sadgs(
            "priors", bird, "--out", run_dir, "--preset", "demo", "--data.downscale", "8",
            "--priors.masks", f"import-gg:{masks}", "--priors.describer", f"file:{hand}",
        )
    assert code == 0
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
    from test_priors_describers import FakeVLM

    run_dir = tmp_path / "run"
    args = [
        "priors", small_scene, "--out", run_dir, "--preset", "demo",
        "--priors.masks", f"import-gg:{small_scene / 'object_mask'}", "--priors.vlm-model", "m",
        "--priors.views-per-track", "3", "--priors.min-view-pixels", "4", "--priors.timeout-s", "5",
    ]
    with FakeVLM([("text", "Wooden bird."), ("text", "a bird"), ("text", "I cannot tell what this is")] + [("text", "table")] * 3) as server:
        assert sadgs(*args, "--priors.describer", f"openai:{server.url}") == 0
        assert len(server.requests) == 6
        assert sadgs(*args, "--priors.describer", f"openai:{server.url}") == 0
        assert len(server.requests) == 6  # every answer came from the cache
    descriptions = read_descriptions(run_dir / "priors" / "descriptions.json")
    assert [e["text"] for e in descriptions[3]] == ["wooden bird", "a bird"]
    assert [e["text"] for e in descriptions[8]] == ["table"] * 3
    log = json.loads((run_dir / "priors" / "descriptions_log.json").read_text())
    assert [r["rejected"] for r in log["rejected"]] == ["not a noun phrase"]
    metrics = RunFolder(run_dir).manifest()["stages"]["priors"]["metrics"]
    assert metrics["vlm_requests"] == 0 and metrics["vlm_cached"] == 6 and metrics["rejected_answers"] == 1
