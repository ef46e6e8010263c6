"""The original SAM's automatic mask generator through `sam_generator`, on a tiny randomly initialised SAM
(the ViT-H checkpoint of the paper is 2.5 GB; the code path is the same)."""

from __future__ import annotations

import numpy as np
import pytest

from sadgs.config import PriorsConfig
from sadgs.priors.masks import detect, sam_generator

torch = pytest.importorskip("torch")
build_sam = pytest.importorskip("segment_anything.build_sam")


def test_random_tiny_sam_generates_an_id_map():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        torch.manual_seed(0)
        model = build_sam._build_sam(
            encoder_embed_dim=32, encoder_depth=1, encoder_num_heads=1, encoder_global_attn_indexes=[0], checkpoint=None
        ).eval()
        cfg = PriorsConfig(points_per_side=2, pred_iou_thresh=-1e9, stability_score_thresh=-1e9, crop_n_layers=0, box_nms_thresh=0.99)
        image = (np.random.default_rng(0).random((36, 50, 3)) * 255).astype(np.uint8)
        ids = detect(sam_generator(model, cfg), image, cfg)
    finally:
        torch.set_num_threads(before)
    assert ids.shape == (36, 50) and ids.dtype == np.int32
    assert ids.max() >= 1 and set(np.unique(ids)) == set(range(ids.max() + 1))
