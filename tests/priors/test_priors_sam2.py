"""The real SAM2 code path with randomly initialised weights: checkpoint loading, automatic masks, and a
3-frame video propagation through `Sam2Propagator` (tiny resolution, so it runs in seconds on a CPU)."""

from __future__ import annotations

import numpy as np
import pytest

from sadgs.config import PriorsConfig
from sadgs.errors import SadgsError
from sadgs.priors.sam_models import build_sam2_model
from sadgs.priors.tracking import Sam2Propagator, TrackBook, id_maps, track
from tiny_models import TINY_SAM2_CONFIG as TINY

torch = pytest.importorskip("torch")
pytest.importorskip("sam2")

# random weights score low: accept every mask the generator proposes
PERMISSIVE = dict(points_per_side=3, pred_iou_thresh=-1e9, stability_score_thresh=-1e9, crop_n_layers=0, box_nms_thresh=0.99)
SIZE = 128  # sam2_image_size: the real code path at an eighth of the released resolution


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """Small tensors on a shared CPU: thread hand-offs cost more than the work (12× faster with one)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def test_a_checkpoint_for_another_config_is_a_one_line_error(tiny_sam2_checkpoint):
    with pytest.raises(SadgsError, match="does not match SAM2 config") as err:
        build_sam2_model(tiny_sam2_checkpoint, "configs/sam2.1/sam2.1_hiera_s.yaml", "cpu")
    assert "\n" not in str(err.value)
    with pytest.raises(SadgsError, match="not a SAM2 config"):
        build_sam2_model(tiny_sam2_checkpoint, "configs/nope.yaml", "cpu")


def test_random_sam2_video_predictor_propagates_three_frames(tiny_sam2_checkpoint, tmp_path):
    predictor = build_sam2_model(tiny_sam2_checkpoint, TINY, "cpu", video=True, image_size=SIZE)
    rng = np.random.default_rng(0)
    frames = [(rng.random((32, 48, 3)) * 255).astype(np.uint8) for _ in range(3)]
    first = np.zeros((32, 48), dtype=np.int32)
    first[4:20, 4:30] = 1
    first[22:30, 30:46] = 2
    detections = {0: [first == 1, first == 2]}
    propagate = Sam2Propagator(predictor, frames, tmp_path)
    try:
        ahead = propagate(0, {7: first == 1, 9: first == 2}, 2)
        assert len(ahead) == 2 and all(set(m) <= {7, 9} for m in ahead)
        assert all(mask.shape == (32, 48) and mask.dtype == bool for m in ahead for mask in m.values())
        frames_out = track(3, lambda t: detections.get(t, []), propagate, TrackBook(min_pixels=1), 5)
    finally:
        propagate.close()
    maps = id_maps(frames_out, (32, 48))
    assert maps[0].max() == 2 and all(m.shape == (32, 48) for m in maps)
    assert not list(tmp_path.iterdir())  # the JPEG folder is removed


def test_stage_tracks_a_small_scene_with_random_sam2(tiny_sam2_checkpoint, tmp_path):
    """The stage's SAM2 path end to end: detection every 5 frames, propagation, compact ids per camera."""
    from helpers.scene_builders import pinhole_colmap_scene

    from sadgs.config import DataConfig
    from sadgs.priors.masks import parse_mask_spec
    from sadgs.priors.stage import tracked_masks
    from sadgs.scene import load_scene

    root = pinhole_colmap_scene(tmp_path / "scene", n=7, size=(48, 32))
    cameras = load_scene(root, DataConfig(test_every=0)).cameras
    cfg = PriorsConfig(**PERMISSIVE, sam2_image_size=SIZE, masks=f"sam2:{tiny_sam2_checkpoint}")
    maps, mapping, order, stats = tracked_masks(cameras, parse_mask_spec(cfg.masks), cfg, tmp_path, torch.device("cpu"))
    assert len(maps) == 7 and all(m.shape == (32, 48) and m.dtype == np.int32 for m in maps)
    assert mapping == {} and sorted(order) == list(range(7))
    assert maps[0].max() >= 1 and stats["events"]["new"] >= 1
    ids = sorted({int(v) for m in maps for v in np.unique(m) if v})
    assert ids == list(range(1, len(ids) + 1))


def test_sam2_input_transforms_run_eagerly_and_the_class_is_put_back(tiny_sam2_checkpoint):
    """sam2 1.1.0 scripts its transforms with torch.jit.script (gone in torch 2.16); ours are the same
    resize and ImageNet normalisation, run eagerly, and sam2's own class is back once the predictor exists."""
    import sam2.sam2_image_predictor as predictor_module
    from sam2.sam2_image_predictor import SAM2ImagePredictor
    from torchvision.transforms import functional as TF

    from sadgs.priors.sam_models import eager_sam2_transforms

    model = build_sam2_model(tiny_sam2_checkpoint, TINY, "cpu", image_size=SIZE)
    original = predictor_module.SAM2Transforms
    with eager_sam2_transforms():
        predictor = SAM2ImagePredictor(model)
    assert predictor_module.SAM2Transforms is original
    image = (np.random.default_rng(0).random((40, 60, 3)) * 255).astype(np.uint8)
    got = predictor._transforms(image)
    resized = TF.resize(TF.to_tensor(image), [SIZE, SIZE], antialias=True)
    expected = TF.normalize(resized, [0.485, 0.456, 0.406], [0.229, 0.224, 0.225])
    assert got.shape == (3, SIZE, SIZE) and torch.allclose(got, expected, atol=1e-6)
    if hasattr(torch.jit, "script"):  # where sam2's scripted transforms still build, both agree
        assert torch.allclose(original(SIZE, 0.0)(image), got, atol=1e-6)
