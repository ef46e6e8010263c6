"""The synthetic scene on disk: determinism, atomic writes, spec errors, LERF labels, the CLI."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import yaml
from PIL import Image, ImageDraw
from scipy import ndimage

from helpers.synth_fixtures import small_scene, small_spec, small_spec_dict, tree_hashes

from sadgs.errors import SadgsError
from sadgs.priors.formats import read_track_mask
from sadgs.synthetic import generate_scene, load_spec
from sadgs.synthetic import generate as generate_module
from sadgs.synthetic.contours import largest_component


def tiny(**overrides):
    base = {"image__width": 32, "image__height": 24, "orbit__views": 12, "sparse__points": 100}
    base.update(overrides)
    return small_spec(**base)


def _hashes_without_timing(root):
    hashes = tree_hashes(root)
    marker = json.loads((root / "synth.json").read_text())
    marker.pop("seconds")
    hashes["synth.json"] = json.dumps(marker, sort_keys=True)
    return hashes


def test_same_seed_gives_identical_files_and_another_seed_differs(tmp_path):
    spec = tiny()
    for name, seed in (("a", 5), ("b", 5), ("c", 6)):
        generate_scene(spec, seed, tmp_path / name, progress=False)
    a, b, c = (_hashes_without_timing(tmp_path / n) for n in "abc")
    assert a == b
    assert len(a) > 12 * 6
    assert a["images/frame_00001.png"] == c["images/frame_00001.png"]  # the geometry does not depend on the seed
    assert a["descriptions.json"] != c["descriptions.json"] and a["sparse/0/points3D.txt"] != c["sparse/0/points3D.txt"]


def test_layout_and_names(tmp_path):
    spec = tiny()
    out = tmp_path / "scene"
    generate_scene(spec, 0, out, progress=False)
    images = sorted(p.name for p in (out / "images").glob("*.png"))
    assert images == [f"frame_{i:05d}.png" for i in range(1, 13)]
    for sub, suffix in (("object_mask", ".png"), ("ground_truth/ids", ".png"), ("ground_truth/depth", ".npy")):
        assert sorted(p.stem for p in (out / sub).iterdir()) == [n[:-4] for n in images]
    with Image.open(out / "ground_truth/ids/frame_00001.png") as img:
        assert img.mode.startswith("I")  # 16-bit
    labels = sorted(p.name for p in (out / "label" / spec.scene).glob("*.json"))
    assert labels == [n.replace(".png", ".json") for n in images]
    assert (out / "synth.json").is_file() and (out / "noise_report.md").is_file() and (out / "preview.png").is_file()
    assert not list(tmp_path.glob(".*"))  # no temporary folder left behind


def test_lerf_labels_match_the_exact_ids(tmp_path_factory):
    from sadgs.synthetic.contours import upscale_mask

    spec, out = small_scene(tmp_path_factory)
    scale = spec.labels.scale
    queries = [o.query for o in spec.objects]
    checked = 0
    for index in range(0, spec.orbit.views, 5):
        label = json.loads((out / "label" / spec.scene / f"frame_{index + 1:05d}.json").read_text())
        assert label["info"] == {
            "name": f"frame_{index + 1:05d}.jpg",
            "height": spec.image.height * scale,
            "width": spec.image.width * scale,
        }
        ids = read_track_mask(out / "ground_truth/ids" / f"frame_{index + 1:05d}.png")
        present = {queries[k - 1] for k in np.unique(ids) if k > 0 and (ids == k).sum() >= spec.labels.min_area_px}
        assert {o["category"] for o in label["objects"]} == present
        for obj in label["objects"]:
            k = queries.index(obj["category"]) + 1
            mask = ids == k
            mask = upscale_mask(mask, scale)
            rows, cols = np.nonzero(mask)
            assert obj["bbox"] == [cols.min(), rows.min(), cols.max(), rows.max()]
            img = Image.new("L", (spec.image.width * scale, spec.image.height * scale), 0)
            poly = [tuple(p) for p in obj["segmentation"]]
            if len(poly) > 1:
                ImageDraw.Draw(img).polygon(poly, fill=1, outline=1)
            else:
                ImageDraw.Draw(img).point(poly, fill=1)
            filled = np.asarray(img).astype(bool)
            assert (filled == ndimage.binary_fill_holes(largest_component(mask))).all()
            checked += 1
    assert checked > 20


def test_existing_folders_are_protected(tmp_path):
    spec = tiny(orbit__views=4)
    other = tmp_path / "other"
    other.mkdir()
    (other / "keep.txt").write_text("mine")
    with pytest.raises(SadgsError, match="not a generated scene"):
        generate_scene(spec, 0, other, progress=False)
    out = tmp_path / "scene"
    generate_scene(spec, 0, out, progress=False)
    with pytest.raises(SadgsError, match="--overwrite"):
        generate_scene(spec, 0, out, progress=False)
    generate_scene(spec, 1, out, overwrite=True, progress=False)
    assert json.loads((out / "synth.json").read_text())["seed"] == 1


def test_a_crash_leaves_no_scene_behind(tmp_path, monkeypatch):
    def boom(*args, **kwargs):
        raise RuntimeError("simulated crash")

    monkeypatch.setattr(generate_module, "simulate_tracker", boom)
    out = tmp_path / "scene"
    with pytest.raises(RuntimeError):
        generate_scene(tiny(orbit__views=4), 0, out, progress=False)
    assert not out.exists() and list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda d: d.update(colour=1), "colour: unknown key"),
        (lambda d: d["objects"][0]["parts"][0].update(shape="blob"), "objects[0].parts[0].shape"),
        (lambda d: d["objects"][1]["parts"][0].pop("radius"), "objects[1].parts[0].radius: required"),
        (lambda d: d["tracker"]["missed"].update(rate=1.5), "tracker.missed.rate"),
        (lambda d: d["tracker"]["id_switch"].update(pairs=[["red_mug", "teapot"]]), "no object named 'teapot'"),
        (lambda d: d["image"].update(width="wide"), "image.width: 'wide' is not an integer"),
        (lambda d: d.update(objects=d["objects"][:3]), "expected 8 to 254 objects"),
        (lambda d: d["objects"][0]["parts"][0].update(height=-0.1), "objects[0].parts[0].height: must be positive"),
        (lambda d: d["objects"][1]["parts"][0].update(thickness=0.5), "objects[1].parts[0].thickness"),
    ],
)
def test_spec_errors_name_the_key(tmp_path, mutate, message):
    data = small_spec_dict()
    mutate(data)
    path = tmp_path / "spec.yaml"
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(SadgsError) as info:
        load_spec(path)
    assert message in str(info.value) and str(path) in str(info.value) and "\n" not in str(info.value)


def test_missing_and_broken_spec_files(tmp_path):
    with pytest.raises(SadgsError, match="spec file not found"):
        load_spec(tmp_path / "nope.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("objects: [unclosed\n")
    with pytest.raises(SadgsError, match="not valid YAML"):
        load_spec(bad)


def test_reentry_object_that_never_leaves_is_a_spec_error(tmp_path):
    data = small_spec_dict(image__width=32, image__height=24, orbit__views=8, sparse__points=50)
    data["tracker"]["reentry"]["object"] = "plate"
    path = tmp_path / "spec.yaml"
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(SadgsError, match="'plate' never leaves the view"):
        generate_scene(load_spec(path), 0, tmp_path / "scene", spec_path=path, progress=False)
    assert not (tmp_path / "scene").exists()


def test_default_spec_is_shipped_and_valid():
    spec = load_spec()
    assert spec.orbit.views == 60 and (spec.image.width, spec.image.height) == (160, 120)
    assert 8 <= len(spec.objects) <= 12


def test_cli_writes_a_scene_and_reports_errors_in_one_line(tmp_path):
    spec_path = tmp_path / "spec.yaml"
    spec_path.write_text(yaml.safe_dump(small_spec_dict(image__width=32, image__height=24, orbit__views=6, sparse__points=50)))
    out = tmp_path / "scene"
    cmd = [sys.executable, "-m", "sadgs", "synth", "--spec", str(spec_path), "--seed", "2", "--out", str(out), "--no-progress"]
    result = subprocess.run(cmd, capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert "wrote" in result.stdout and (out / "synth.json").is_file()
    again = subprocess.run(cmd, capture_output=True, text=True)
    assert again.returncode == 2 and again.stderr.count("\n") == 1 and "--overwrite" in again.stderr

