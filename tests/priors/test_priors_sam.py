"""The original SAM's automatic mask generator through `sam_generator`, on a tiny randomly initialised SAM
(the ViT-H checkpoint of the paper is 2.5 GB; the code path is the same)."""

from __future__ import annotations

import numpy as np
import pytest

from sadgs.config import PriorsConfig
from sadgs.priors.masks import detect
from sadgs.priors.sam_models import sam_generator
from tiny_models import tiny_sam

torch = pytest.importorskip("torch")
pytest.importorskip("segment_anything")


def test_random_tiny_sam_generates_an_id_map():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        model = tiny_sam()
        cfg = PriorsConfig(points_per_side=2, pred_iou_thresh=-1e9, stability_score_thresh=-1e9, crop_n_layers=0, box_nms_thresh=0.99)
        image = (np.random.default_rng(0).random((36, 50, 3)) * 255).astype(np.uint8)
        ids = detect(sam_generator(model, cfg), image, cfg)
    finally:
        torch.set_num_threads(before)
    assert ids.shape == (36, 50) and ids.dtype == np.int32
    assert ids.max() >= 1 and set(np.unique(ids)) == set(range(ids.max() + 1))
