import json
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest
from helpers.scene_builders import pinhole_colmap_scene

from sadgs.cli import main

REPO = Path(__file__).resolve().parents[2]


@dataclass
class Result:
    returncode: int
    stdout: str
    stderr: str


@pytest.fixture
def sadgs(capsys):
    """Run the CLI in this process (fast) and return its exit code and output."""

    def run(*args: str) -> Result:
        with pytest.raises(SystemExit) as info:
            main(list(args))
        out = capsys.readouterr()
        return Result(int(info.value.code or 0), out.out, out.err)

    return run


def field(stdout: str, name: str) -> str:
    return next(line for line in stdout.splitlines() if line.startswith(name + " ")).split(None, 1)[1]


@pytest.mark.parametrize(
    "scene, extra, cameras, fmt",
    [("bird", [], "184", "colmap"), ("bird", ["--data.format", "llff"], "184", "llff"), ("fern", [], "20", "llff"), ("fox", [], "67", "transforms")],
)
def test_inspect_real_captures(sadgs, shared_data, scene, extra, cameras, fmt):
    result = sadgs("inspect", str(shared_data / scene), *extra)
    assert result.returncode == 0, result.stderr
    assert field(result.stdout, "format") == fmt
    assert field(result.stdout, "cameras") == cameras


def test_inspect_reports_split_points_downscale_and_priors(sadgs, tmp_path):
    pinhole_colmap_scene(tmp_path, n=9, size=(32, 24))
    (tmp_path / "object_mask").mkdir()
    (tmp_path / "descriptions.json").write_text(json.dumps({}))
    result = sadgs("inspect", str(tmp_path), "--data.downscale", "2")
    assert result.returncode == 0, result.stderr
    assert field(result.stdout, "split").startswith("train 7, test 2")
    assert field(result.stdout, "points") == "50 sparse points"
    assert field(result.stdout, "resolution") == "16x12 ×9 (downscale 2)"
    assert field(result.stdout, "object_mask").startswith("present")
    assert field(result.stdout, "descriptions").startswith("present")
    assert field(result.stdout, "label") == "absent"


def test_inspect_bad_input_is_one_line_exit_2(sadgs, tmp_path):
    pinhole_colmap_scene(tmp_path, n=2, size=(64, 48))
    path = tmp_path / "images" / "001.png"
    path.write_bytes(path.read_bytes()[:200])  # header intact, data truncated
    env = {"PYTHONPATH": str(REPO / "src"), "PATH": "/usr/bin:/bin"}
    result = subprocess.run([sys.executable, "-m", "sadgs", "inspect", str(tmp_path)], capture_output=True, text=True, env=env)
    assert result.returncode == 2
    assert result.stderr.strip().count("\n") == 0 and "Traceback" not in result.stderr
    assert "001.png: corrupt image" in result.stderr
    missing = sadgs("inspect", str(tmp_path / "absent"))
    assert missing.returncode == 2 and "scene folder not found" in missing.stderr


def test_inspect_says_what_geometry_does_without_sparse_points(sadgs, tmp_path, monkeypatch):
    pinhole_colmap_scene(tmp_path, n=4, size=(32, 24))
    (tmp_path / "sparse" / "0" / "points3D.txt").write_text("")
    result = sadgs("inspect", str(tmp_path))
    assert result.returncode == 0, result.stderr
    assert field(result.stdout, "points") == ("0 sparse points: geometry will triangulate them from the poses "
                                              "(pycolmap; `sadgs points DATA --out RUN` runs it alone)")
    # An older pycolmap without the triangulation API: the frustum samples, and why.
    import pycolmap

    monkeypatch.delattr(pycolmap, "match_image_pairs")
    fallback = field(sadgs("inspect", str(tmp_path)).stdout, "points")
    assert fallback.startswith("0 sparse points: geometry will start from points sampled along the training rays")
    assert "has no match_image_pairs" in fallback


def test_inspect_fox_will_triangulate(sadgs, shared_data):
    result = sadgs("inspect", str(shared_data / "fox"), "--data.missing-images", "skip", "--data.downscale", "4")
    assert result.returncode == 0, result.stderr
    assert field(result.stdout, "points").startswith("0 sparse points: geometry will triangulate them from the poses")
    assert field(result.stdout, "resolution") == "270x480 ×67 (downscale 4)"
