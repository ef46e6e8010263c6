"""The real SAM2 code path with randomly initialised weights: checkpoint loading, automatic masks, and a
3-frame video propagation through `Sam2Propagator` (tiny resolution, so it runs in seconds on a CPU)."""

from __future__ import annotations

import numpy as np
import pytest

from sadgs.config import PriorsConfig
from sadgs.errors import SadgsError
from sadgs.priors.masks import build_sam2_model, detect, sam2_generator
from sadgs.priors.tracking import Sam2Propagator, TrackBook, id_maps, track

torch = pytest.importorskip("torch")
pytest.importorskip("sam2")

TINY = "configs/sam2.1/sam2.1_hiera_t.yaml"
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


@pytest.fixture(scope="module")
def random_checkpoint(tmp_path_factory):
    from sam2.build_sam import build_sam2

    torch.manual_seed(0)
    model = build_sam2(TINY, None, device="cpu")
    path = tmp_path_factory.mktemp("sam2") / "sam2.1_hiera_tiny.pt"
    torch.save({"model": model.state_dict()}, path)
    return path


def test_random_sam2_generates_an_id_map(random_checkpoint):
    model = build_sam2_model(random_checkpoint, None, "cpu", image_size=SIZE)  # config inferred from the name
    cfg = PriorsConfig(**PERMISSIVE, min_mask_fraction=1e-3)
    rng = np.random.default_rng(0)
    image = (rng.random((48, 64, 3)) * 255).astype(np.uint8)
    image[10:30, 10:40] = [250, 20, 20]
    ids = detect(sam2_generator(model, cfg), image, cfg)
    assert ids.shape == (48, 64) and ids.dtype == np.int32
    assert ids.max() >= 1
    assert set(np.unique(ids)) == set(range(ids.max() + 1))  # compact ids 0..K


def test_a_checkpoint_for_another_config_is_a_one_line_error(random_checkpoint):
    with pytest.raises(SadgsError, match="does not match SAM2 config") as err:
        build_sam2_model(random_checkpoint, "configs/sam2.1/sam2.1_hiera_s.yaml", "cpu")
    assert "\n" not in str(err.value)
    with pytest.raises(SadgsError, match="not a SAM2 config"):
        build_sam2_model(random_checkpoint, "configs/nope.yaml", "cpu")


def test_random_sam2_video_predictor_propagates_three_frames(random_checkpoint, tmp_path):
    predictor = build_sam2_model(random_checkpoint, TINY, "cpu", video=True, image_size=SIZE)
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
