"""`sadgs query` and `sadgs export` on a tiny hand-built run: two clusters whose φ outputs are known texts."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from sadgs.cli import main
from sadgs.config import preset
from sadgs.gaussians.model import Gaussians
from sadgs.gaussians.ply import load_ply, save_ply
from sadgs.run_folder import RunFolder, query_slug
from sadgs.semantic.head import ProjectionHead, save_head

W, H, FOCAL = 32, 24, 30.0
SW, SH = 512, 384
"""The query images' size: 512 px on the long side."""
LEFT, RIGHT = np.array([-0.5, 0.0, 3.0]), np.array([0.5, 0.0, 3.0])


def _scene(root: Path) -> Path:
    """COLMAP text model: three pinhole cameras at the origin (small x shifts) looking down +z."""
    sparse = root / "sparse" / "0"
    sparse.mkdir(parents=True)
    (sparse / "cameras.txt").write_text(f"1 PINHOLE {W} {H} {FOCAL} {FOCAL} {W / 2} {H / 2}\n")
    rows = [f"{i + 1} 1 0 0 0 {-0.02 * i} 0 0 1 {i:03d}.png\n" for i in range(3)]
    (sparse / "images.txt").write_text("".join(row + "\n" for row in rows))
    (sparse / "points3D.txt").write_text("")
    (root / "images").mkdir()
    rng = np.random.default_rng(0)
    for i in range(3):
        Image.fromarray(rng.integers(0, 256, (H, W, 3), dtype=np.uint8)).save(root / "images" / f"{i:03d}.png")
    return root


def _gaussians() -> tuple[Gaussians, int]:
    """20 opaque Gaussians with feature e0 at LEFT, 20 with e1 at RIGHT, 5 transparent e0 ones out of view."""
    rng = np.random.default_rng(1)
    means = np.concatenate([LEFT + rng.normal(scale=0.03, size=(20, 3)), RIGHT + rng.normal(scale=0.03, size=(20, 3)),
                            np.array([4.0, 0.0, 3.0]) + rng.normal(scale=0.03, size=(5, 3))])
    n = len(means)
    features = np.zeros((n, 16), np.float32)
    features[:20, 0] = features[40:, 0] = 1.0
    features[20:40, 1] = 1.0
    logit_opacity = np.full(n, 3.0, np.float32)
    logit_opacity[40:] = -6.0
    g = Gaussians(
        means=torch.tensor(means, dtype=torch.float32), quats=torch.tensor([[1.0, 0, 0, 0]] * n),
        log_scales=torch.full((n, 3), math.log(0.08)), logit_opacities=torch.from_numpy(logit_opacity),
        sh0=torch.zeros(n, 1, 3), shN=torch.zeros(n, 0, 3), features=torch.from_numpy(features),
    )
    return g, 20


def _head(apple: np.ndarray, chair: np.ndarray) -> ProjectionHead:
    """φ(e0) = embedding of "red apple", φ(e1) = embedding of "wooden chair" (h keeps the first 16 inputs)."""
    head = ProjectionHead(16, 128, apple.shape[0])
    with torch.no_grad():
        head.fc1.weight.zero_()
        head.fc1.weight[:16, :16] = torch.eye(16)
        head.fc1.bias.zero_()
        head.fc2.weight.zero_()
        head.fc2.weight[:, 0] = torch.from_numpy(apple)
        head.fc2.weight[:, 1] = torch.from_numpy(chair)
        head.fc2.bias.zero_()
    return head


@pytest.fixture
def run_dir(tmp_path: Path, minilm_encoder) -> Path:
    scene = _scene(tmp_path / "scene")
    run = RunFolder(tmp_path / "run")
    run.save_config(preset("paper"))  # T = 0.1, relevancy threshold 0.5: the thresholds below assume them
    run.set_data(scene)
    apple, chair = minilm_encoder.encode(["red apple", "wooden chair"])
    g, _ = _gaussians()
    with run.stage("semantic") as rec:
        semantic = run.stage_dir("semantic")
        save_ply(semantic / "point_cloud.ply", g)
        save_head(_head(apple, chair), semantic, encoder="minilm")
        for name in ("point_cloud.ply", "head.json", "head.safetensors"):
            rec.output(semantic / name)
    return run.root


def _cli(capsys, *args: str) -> tuple[int, str, str]:
    with pytest.raises(SystemExit) as exit_info:
        main([str(a) for a in args])
    out, err = capsys.readouterr()
    return int(exit_info.value.code), out, err


def _pixel(point: np.ndarray, shift: float = 0.0, scale: float = 1.0) -> tuple[int, int]:
    """(row, col) where a world point lands in camera `shift` rendered `scale`× the image size (OpenCV
    pinhole, pixel centres at +0.5)."""
    x, y, z = point + np.array([shift, 0, 0])
    return int(scale * (FOCAL * y / z + H / 2)), int(scale * (FOCAL * x / z + W / 2))


def test_query_writes_maps_and_localizes(run_dir: Path, capsys) -> None:
    code, out, err = _cli(capsys, "query", run_dir, "--queries", "red apple", "--runtime.device", "cpu")
    assert code == 0, err
    folder = run_dir / "query" / query_slug("red apple")
    assert folder.name == "red_apple"
    assert sorted(p.name for p in folder.iterdir()) == [
        "000_mask.png", "000_overlay.png", "000_relevancy.npy", "000_relevancy.png", "figure.png", "object.png",
        "query.json"]  # the test view, and the object in 3D rendered alone
    rel = np.load(folder / "000_relevancy.npy")
    # rendered with 512 px on the long side (the camera's intrinsics scaled), not upscaled
    assert rel.shape == (SH, SW) and rel.dtype == np.float32
    left, right = _pixel(LEFT, scale=SW / W), _pixel(RIGHT, scale=SW / W)
    assert rel[left] > 0.9 and rel[left] > rel[right] + 0.3
    mask = np.asarray(Image.open(folder / "000_mask.png"))
    assert mask[left] == 255 and mask[right] == 0
    summary = json.loads((folder / "query.json").read_text())
    view = summary["views"]["000.png"]
    x, y = view["best_pixel_xy"]
    # normalised features make r flat over the whole footprint, so the peak is somewhere on the left blob
    assert abs(x - left[1]) <= 5 * SW / W and abs(y - left[0]) <= 5 * SW / W and mask[y, x] == 255
    assert view["mask_area_px"] == int((mask == 255).sum()) > 0 and view["size_wh"] == [SW, SH]
    assert summary["relevancy"] == "canonical" and summary["temperature_source"] == "given"
    # 3D: the most relevant Gaussian is in the left cluster, not among the transparent ones at x = 4
    assert np.linalg.norm(np.array(summary["gaussian"]["position"]) - LEFT) < 0.2
    assert summary["gaussian"]["selected"] == 20 and summary["encoder"] == "minilm"
    assert "most relevant pixel" in out and "3D: most relevant Gaussian" in out
    with Image.open(folder / "000_overlay.png") as img:
        assert img.size == (SW, SH) and img.mode == "RGB"
        pixels = np.asarray(img)
    outline = np.all(pixels == (255, 220, 0), axis=-1)
    assert outline.any() and (mask[outline] == 255).all()  # the outline is drawn on the mask's boundary
    assert (pixels[y, x] == 255).all()  # the best pixel is marked
    with Image.open(folder / "figure.png") as img:
        assert img.size[0] >= 3 * 512  # three panels, each at least as wide as the render
    # the default two training views see a few of the cluster's Gaussians for less than a pixel (see the export test)
    assert 0 < summary["object"]["gaussians"] <= 20 and summary["object"]["figure"] == "object.png"


def test_query_named_views_and_export(run_dir: Path, tmp_path: Path, capsys) -> None:
    code, _, err = _cli(capsys, "query", run_dir, "--queries", "wooden chair", "--views", "001.png", "002", "--runtime.device", "cpu")
    assert code == 0, err
    folder = run_dir / "query" / "wooden_chair"
    rel = np.load(folder / "002_relevancy.npy")
    assert (folder / "001_relevancy.npy").exists() and not (folder / "000_relevancy.npy").exists()
    assert rel[_pixel(RIGHT, -0.04, SW / W)] > 0.9

    # the two training views are 32×24: a Gaussian here puts 0.6 to 11 pixels' worth of blending weight into
    # them, so below the default of one pixel some of the cluster counts as never seen
    out_ply = tmp_path / "apple.ply"
    code, out, err = _cli(capsys, "export", run_dir, "--queries", "red apple", "--out", out_ply, "--runtime.device", "cpu")
    assert code == 0, err
    rarely_seen = load_ply(out_ply)
    assert 0 < len(rarely_seen) < 20
    np.testing.assert_allclose(rarely_seen.means.numpy(), rarely_seen.means.numpy().clip(LEFT - 0.15, LEFT + 0.15))
    code, out, err = _cli(capsys, "export", run_dir, "--queries", "red apple", "--out", out_ply, "--runtime.device", "cpu",
                          "--query.extract-min-weight", "0.1")
    assert code == 0, err
    exported = load_ply(out_ply)
    assert len(exported) == 20 and exported.features is None  # the whole left cluster, nothing of the right one
    np.testing.assert_allclose(exported.means.mean(0).numpy(), LEFT, atol=0.05)
    assert "wrote 20 of 45 Gaussians" in out

    both = tmp_path / "both.ply"
    code, out, err = _cli(capsys, "export", run_dir, "--queries", "red apple", "wooden chair", "--out", both,
                          "--query.extract-min-weight", "0.1")
    assert code == 0, err
    assert len(load_ply(both)) == 40 and "wrote 40 of 45 Gaussians" in out  # the union of the two selections


def test_export_finds_the_object_when_no_pixel_reaches_the_absolute_threshold(run_dir: Path, tmp_path: Path,
                                                                            capsys) -> None:
    """The scene-range masks (the default) need no absolute threshold: with one no pixel passes, the export
    still writes the left cluster, while the threshold masks refuse in one line."""
    out_ply = tmp_path / "apple.ply"
    given = ("export", run_dir, "--queries", "red apple", "--out", out_ply, "--query.relevancy-threshold", "1.0",
             "--query.extract-min-weight", "0.1")
    code, out, err = _cli(capsys, *given)
    assert code == 0, err
    assert "relevancy above 0.7 of its range over the training views and above 0.5" in out and "wrote 20 of 45 Gaussians" in out
    np.testing.assert_allclose(load_ply(out_ply).means.mean(0).numpy(), LEFT, atol=0.05)
    out_ply.unlink()
    code, out, err = _cli(capsys, *given, "--query.extract-masks", "threshold")
    assert code != 0 and "no Gaussian puts 0.6" in err and not out_ply.exists()


def test_scene_range_masks_are_the_same_whether_the_maps_are_kept_or_rendered_again(run_dir: Path) -> None:
    from sadgs.config import RuntimeConfig
    from sadgs.query.extract import mask_weights, relevancy_range, training_cameras
    from sadgs.query.field import SemanticField
    from sadgs.runtime import resolve_runtime

    field = SemanticField.open(run_dir, RunFolder(run_dir).load_config(), resolve_runtime(RuntimeConfig(device="cpu", backend="torch")))
    folded = field.folded(["red apple", "wooden chair"])
    cameras = training_cameras(field)
    assert [c.name for c in cameras] == [c.name for c in field.cameras if c.split == "train"] and cameras
    low, high, maps = relevancy_range(field, folded, cameras)
    assert maps is not None and len(maps) == len(cameras)
    assert torch.equal(low, torch.stack([m.amin(dim=(1, 2)) for m in maps]).amin(0))
    assert torch.equal(high, torch.stack([m.amax(dim=(1, 2)) for m in maps]).amax(0)) and (high > low).all()
    assert relevancy_range(field, folded, cameras, cache_bytes=0)[2] is None
    kept = mask_weights(field, folded, None)
    again = mask_weights(field, folded, None, cache_bytes=0)
    for a, b in zip(kept, again):
        np.testing.assert_array_equal(a, b)
    assert kept[0][0, :20].sum() > 0 and kept[0][0, 20:40].sum() == 0  # the apple's masks: the left cluster only
    assert mask_weights(field, field.folded(["quantum spaceship"]), None)[0].sum() == 0


def test_the_scene_range_cut_is_the_level_of_the_range_never_below_the_neutral_relevancy() -> None:
    from sadgs.query.extract import scene_range_cut

    cut = scene_range_cut(torch.tensor([0.2, 0.1, 0.6]), torch.tensor([0.9, 0.45, 0.6]), 0.7)
    torch.testing.assert_close(cut, torch.tensor([0.69, 0.5, 0.6]))  # a query whose best pixel is 0.45 gets no mask


def test_export_keeps_the_connected_part_around_the_best_match() -> None:
    from sadgs.query.extract import connected_part

    rng = np.random.default_rng(0)
    blob = rng.normal(scale=0.02, size=(30, 3))
    floaters = np.array([[0.5, 0.0, 0.0], [0.52, 0.0, 0.0], [-0.6, 0.2, 0.0]])
    points = np.concatenate([blob, floaters])
    kept = connected_part(points, np.full(len(points), 0.02), seed=0, scale=2.0)
    assert kept[:30].all() and not kept[30:].any()
    # a seed among the floaters keeps its own touching pair only
    assert np.flatnonzero(connected_part(points, np.full(len(points), 0.02), seed=30, scale=2.0)).tolist() == [30, 31]


def test_export_keeps_gaussians_with_the_share_of_their_weight_inside_the_masks(run_dir: Path) -> None:
    """The share test on hand-made blending weights: the left cluster's Gaussians put 0.55, 0.65 or all of their
    weight inside the masks; only those at or above `extract_share` pass, the transparent and unseen never."""
    import dataclasses

    from sadgs.config import RuntimeConfig
    from sadgs.query.extract import select_object
    from sadgs.query.field import SemanticField
    from sadgs.runtime import resolve_runtime

    cfg = RunFolder(run_dir).load_config()
    field = SemanticField.open(run_dir, cfg, resolve_runtime(RuntimeConfig(device="cpu", backend="torch")))
    seen = np.full(45, 10.0)
    seen[5] = 0.5  # below one pixel: never counted as seen
    share = np.zeros(45)
    share[:20] = np.tile([0.55, 0.65, 1.0, 1.0], 5)
    share[40:] = 1.0  # the transparent ones
    for extract_share, expected in ((0.5, [i for i in range(20) if i != 5]),
                                    (0.6, [i for i in range(20) if i % 4 != 0 and i != 5]),
                                    (0.7, [i for i in range(20) if i % 4 in (2, 3) and i != 5])):
        chosen = dataclasses.replace(field, cfg=dataclasses.replace(
            cfg, query=dataclasses.replace(cfg.query, extract_share=extract_share)))
        extraction = select_object(chosen, share * seen, seen)
        assert np.flatnonzero(extraction.selected).tolist() == expected, extract_share
        assert extraction.candidates == len(expected) and extraction.best in expected


def test_several_queries_share_one_extraction_pass_with_the_numbers_of_each_alone(run_dir: Path) -> None:
    from sadgs.config import RuntimeConfig
    from sadgs.query.extract import extract_objects, mask_weights
    from sadgs.query.field import SemanticField
    from sadgs.runtime import resolve_runtime

    field = SemanticField.open(run_dir, RunFolder(run_dir).load_config(), resolve_runtime(RuntimeConfig(device="cpu", backend="torch")))
    texts = ["red apple", "wooden chair"]
    inside, seen = mask_weights(field, field.folded(texts), field.threshold)
    assert inside.shape == (2, 45) and seen.shape == (45,)
    for row, text in zip(inside, texts):
        alone, seen_alone = mask_weights(field, field.folded([text]), field.threshold)
        np.testing.assert_allclose(row, alone[0], rtol=1e-6, atol=1e-9)
        np.testing.assert_allclose(seen, seen_alone, rtol=1e-6, atol=1e-9)
    assert inside[0, :20].sum() > 0 and inside[0, 20:40].sum() == 0  # the apple's masks cover the left cluster only
    both = extract_objects(field, field.folded(texts))
    assert [e.selected.tolist() for e in both] == [extract_objects(field, field.folded([t]))[0].selected.tolist() for t in texts]


@pytest.mark.parametrize(
    "args, message",
    [
        (("query", "{run}", "--queries", "  "), "empty query"),
        (("export", "{run}", "--queries", "", "--out", "{tmp}/x.ply"), "empty query"),
        (("query", "{run}", "--queries", "red apple", "--views", "nope.png"), "unknown view 'nope.png'"),
        (("query", "{tmp}/missing", "--queries", "red apple"), "run folder not found"),
        (("query", "{tmp}", "--queries", "red apple"), "not a run folder (no config.json)"),
        (("query", "{bare}", "--queries", "red apple"), "no semantic stage"),
        (("export", "{run}", "--queries", "red apple", "--out", "{tmp}/x.txt"), "path ending in .ply"),
        (("query", "{run}", "--queries", "red apple", "--decoding.temperature", "0"), "--decoding.temperature 0.0: must be > 0"),
        (("export", "{run}", "--queries", "red apple", "--out", "{tmp}/x.ply", "--decoding.canonical-phrases"),
         "--decoding.canonical-phrases is empty"),
        (("export", "{run}", "--queries", "red apple", "--out", "{tmp}/x.ply", "--query.relevancy-threshold", "1.0",
          "--query.extract-masks", "threshold"),
         "no Gaussian puts 0.6 of its blending weight inside the masks of 'red apple' (relevancy > 1.000); lower "
         "--query.relevancy-threshold or --query.extract-share"),
        (("export", "{run}", "--queries", "red apple", "--out", "{tmp}/x.ply", "--query.extract-min-weight", "1e6"),
         "(relevancy above 0.7 of its range over the training views and above 0.5); lower --query.extract-level"),
        (("export", "{run}", "--queries", "quantum spaceship", "--out", "{tmp}/x.ply"),
         "no Gaussian puts 0.6 of its blending weight inside the masks of 'quantum spaceship' (relevancy above 0.7"),
        (("export", "{run}", "--queries", "red apple", "--out", "{tmp}/x.ply", "--query.extract-level", "1"),
         "--query.extract-level 1.0: must be in [0, 1)"),
        (("query", "{run}", "--queries", "red apple", "--query.extract-level", "-0.5"),
         "--query.extract-level -0.5: must be in [0, 1)"),
        (("export", "{run}", "--queries", "red apple", "--out", "{tmp}/x.ply", "--query.extract-share", "0"),
         "--query.extract-share 0.0 must be in (0, 1]"),
        (("query", "{run}", "--queries", "red apple", "--decoding.relevancy", "scene"),
         "anchors.json: not found: the scene-aware relevancy and the derived calibration need the run's anchors"),
        (("query", "{run}", "--queries", "red apple", "--decoding.temperature", "None"), "run `sadgs priors` first"),
        (("query", "{run}", "--queries", "red apple", "--decoding.negative-margin", "-1", "--decoding.relevancy", "scene"),
         "--decoding.negative-margin -1.0: must be >= 0"),
        (("query", "{run}", "--queries", "red apple", "--query.image-size", "4"), "--query.image-size 4"),
    ],
)
def test_bad_input(run_dir: Path, tmp_path: Path, capsys, args, message: str) -> None:
    bare = RunFolder(tmp_path / "bare")
    bare.save_config(preset("paper"))
    filled = [a.format(run=run_dir, tmp=tmp_path, bare=bare.root) for a in args] + ["--runtime.device", "cpu"]
    code, _, err = _cli(capsys, *filled)
    assert code == 2 and message in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "x.ply").exists()


def test_query_decodes_with_the_runs_recorded_settings_and_records_overrides(run_dir: Path, capsys) -> None:
    run = RunFolder(run_dir)
    run.save_config(preset("demo"))  # T = 1, relevancy threshold 0.6
    code, out, err = _cli(capsys, "query", run_dir, "--queries", "red apple", "plate")
    assert code == 0, err
    for text in ("red apple", "plate"):
        summary = json.loads((run.query_dir(text) / "query.json").read_text())
        assert summary["temperature"] == 1.0 and summary["relevancy_threshold"] == 0.6
    assert "overriding" not in out and "overrides" not in run.manifest()

    code, out, err = _cli(capsys, "query", run_dir, "--queries", "red apple", "--decoding.temperature", "0.1")
    assert code == 0, err
    assert "overriding" in out and "decoding.temperature 1.0 → 0.1" in out
    assert run.manifest()["overrides"][-1]["command"] == "query"
    assert run.manifest()["overrides"][-1]["changes"] == ["decoding.temperature 1.0 → 0.1"]
    assert json.loads((run.query_dir("red apple") / "query.json").read_text())["temperature"] == 0.1
    assert run.load_config().decoding.temperature == 1.0  # an override is not written back into config.json
