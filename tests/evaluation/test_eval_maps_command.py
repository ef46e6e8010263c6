"""`sadgs eval-maps`: scoring saved maps end to end, and its one-line errors."""

import json

import numpy as np
import pytest
from PIL import Image

from sadgs.cli import main
from sadgs.evaluation.labels import label_object, write_lerf_label

H, W = 30, 80


def band(c0, c1):
    m = np.zeros((H, W), np.float32)
    m[:, c0: c1 + 1] = 1.0
    return m


def square(x0, y0, x1, y1):
    return [[x0, y0], [x1, y0], [x1, y1], [x0, y1]]


@pytest.fixture
def lerf(tmp_path):
    labels, maps = tmp_path / "label", tmp_path / "maps"
    write_lerf_label(labels / "frame_00003.json", "frame_00003.jpg", H, W, [
        label_object("cup", square(0, 0, 29, H - 1), [0, 0, 29, H - 1]),
        label_object("bowl", square(0, 0, 29, H - 1), [60, 0, 79, H - 1]),
    ])
    (maps / "frame_00003").mkdir(parents=True)
    np.save(maps / "frame_00003" / "cup.npy", band(0, 29))
    np.save(maps / "frame_00003" / "bowl.npy", band(10, 39))
    return labels, maps


def run_cli(capsys, *args):
    with pytest.raises(SystemExit) as exc:
        main(["eval-maps", *map(str, args)])
    captured = capsys.readouterr()
    return exc.value.code, captured.out, captured.err


def test_eval_maps_lerf(lerf, capsys, tmp_path):
    labels, maps = lerf
    out = tmp_path / "result.json"
    code, stdout, _ = run_cli(capsys, "--protocol", "lerf-ovs", "--maps", maps, "--labels", labels, "--out", out)
    assert code == 0
    data = json.loads(out.read_text())
    assert data["summary"]["miou"] == pytest.approx((1.0 + 20 / 40) / 2)
    assert data["summary"]["localization_accuracy"] == pytest.approx(0.5)  # cup's peak is in its box; bowl's is not
    queries = {q["category"]: q for q in data["frames"][0]["queries"]}
    assert queries["cup"]["hit"] is True and queries["bowl"]["hit"] is False
    assert data["frames"][0]["index"] == 2
    assert "| lerf-ovs | 1 | 2 | 75.00 | 50.00 |" in stdout


def test_eval_maps_missing_map(lerf, capsys):
    labels, maps = lerf
    (maps / "frame_00003" / "bowl.npy").unlink()
    code, _, err = run_cli(capsys, "--protocol", "lerf-ovs", "--maps", maps, "--labels", labels)
    assert code == 2 and "bowl.npy: no relevancy map for a labelled (frame, query)" in err and "--missing zero" in err
    assert len(err.strip().splitlines()) == 1
    assert not (maps / "eval_lerf-ovs.json").exists()
    code, _, err = run_cli(capsys, "--protocol", "lerf-ovs", "--maps", maps, "--labels", labels, "--missing", "zero")
    assert code == 0 and "1 labelled map(s) missing" in err
    data = json.loads((maps / "eval_lerf-ovs.json").read_text())
    assert data["summary"]["missing"] == 1 and data["summary"]["miou"] == pytest.approx(0.5)


def test_eval_maps_bad_input(lerf, capsys, tmp_path):
    labels, maps = lerf
    np.save(maps / "frame_00003" / "bowl.npy", np.zeros((H, W + 1), np.float32))
    code, _, err = run_cli(capsys, "--protocol", "lerf-ovs", "--maps", maps, "--labels", labels)
    assert code == 2 and "bowl.npy: map shape (30, 81) does not match the label size 30×80" in err
    np.save(maps / "frame_00003" / "bowl.npy", np.zeros((H, W), np.uint8))
    code, _, err = run_cli(capsys, "--protocol", "lerf-ovs", "--maps", maps, "--labels", labels)
    assert code == 2 and "bowl.npy: map dtype uint8 is not floating point" in err
    (maps / "frame_00003" / "bowl.npy").write_bytes(b"junk")
    code, _, err = run_cli(capsys, "--protocol", "lerf-ovs", "--maps", maps, "--labels", labels)
    assert code == 2 and "bowl.npy: not a readable .npy array" in err
    code, _, err = run_cli(capsys, "--protocol", "lerf", "--maps", maps, "--labels", labels)
    # --protocol is a choice: the parser names the valid ones
    assert code == 2 and "invalid choice 'lerf'" in err and all(p in err for p in ("'lerf-ovs-v2'", "'mip360-gags'", "'3d-ovs'"))
    code, _, err = run_cli(capsys, "--protocol", "lerf-ovs", "--maps", tmp_path / "none", "--labels", labels)
    assert code == 2 and "maps folder not found" in err
    code, _, err = run_cli(capsys, "--protocol", "lerf-ovs", "--maps", maps, "--labels", tmp_path / "none")
    assert code == 2 and "label folder not found" in err


@pytest.mark.parametrize("protocol", ["3d-ovs", "3d-ovs-v2"])
def test_eval_maps_3d_ovs_resizes_masks_to_the_maps(tmp_path, capsys, protocol):
    seg, maps = tmp_path / "scene" / "segmentations", tmp_path / "maps"
    (seg / "02").mkdir(parents=True)
    (seg / "classes.txt").write_text("table\nchair\n")
    full = np.zeros((2 * H, 2 * W), np.uint8)
    full[:, : 2 * 30] = 255  # chair: left 30 columns at map size
    Image.fromarray(full).save(seg / "02" / "chair.png")
    Image.fromarray(255 - full).save(seg / "02" / "table.png")
    (maps / "02").mkdir(parents=True)
    np.save(maps / "02" / "chair.npy", band(0, 29))
    np.save(maps / "02" / "table.npy", 1.0 - band(0, 29))
    code, _, _ = run_cli(capsys, "--protocol", protocol, "--maps", maps, "--labels", tmp_path / "scene")
    assert code == 0
    data = json.loads((maps / f"eval_{protocol}.json").read_text())
    assert [q["category"] for q in data["frames"][0]["queries"]] == ["chair", "table"]
    assert data["summary"]["miou"] == pytest.approx(1.0)
    assert data["summary"]["pixel_accuracy"] == (1.0 if protocol == "3d-ovs" else None)
