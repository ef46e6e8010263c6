"""Mask dedup, ordering and painting on synthetic mask sets; spec parsing and checkpoint errors."""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
import pytest

from sadgs.config import PriorsConfig
from sadgs.errors import SadgsError
from sadgs.priors.masks import grid_iou, mask_grid, masks_to_id_map, nms_masks, paint_id_map, parse_mask_spec
from sadgs.priors.sam_models import build_sam2_model, build_sam_model, sam2_config_for


def box(h, w, y0, y1, x0, x1):
    m = np.zeros((h, w), dtype=bool)
    m[y0:y1, x0:x1] = True
    return m


def test_grid_iou_is_exact_for_block_aligned_masks_and_one_on_itself():
    a = box(64, 64, 0, 32, 0, 32)
    b = box(64, 64, 0, 32, 16, 48)
    odd = box(64, 64, 3, 7, 5, 9)
    grid = mask_grid(np.stack([a, b, odd]), 16)
    iou = grid_iou(grid, grid)
    assert iou[0, 1] == pytest.approx(512 / 1536)
    assert np.allclose(np.diag(iou), 1.0)
    assert iou[0, 2] > 0 and iou[1, 2] == 0


def test_nms_drops_duplicates_and_parts_but_keeps_objects_on_a_table():
    h, w = 100, 120
    table = box(h, w, 40, 100, 0, 120)
    cup = box(h, w, 50, 60, 10, 20)
    table[cup] = False  # SAM's table mask leaves the objects standing on it out
    table_dup = table.copy()
    table_dup[99, :] = False
    mug = box(h, w, 10, 30, 60, 90)
    mug_handle = box(h, w, 12, 20, 60, 64)  # a part of the mug, scored lower
    masks = np.stack([table, cup, table_dup, mug, mug_handle])
    scores = np.array([0.9, 0.8, 0.85, 0.95, 0.7])
    keep = nms_masks(masks, scores, PriorsConfig())
    assert sorted(keep.tolist()) == [0, 1, 3]


def test_painting_puts_small_masks_on_top_and_drops_hidden_ones():
    big = box(50, 50, 0, 50, 0, 50)
    small = box(50, 50, 10, 20, 10, 20)
    hidden = box(50, 50, 30, 31, 30, 31)
    ids = paint_id_map(np.stack([small, big, hidden]), min_pixels=2)
    assert ids.dtype == np.int32
    # big gets id 1 (painted first), small id 2 on top; the one-pixel mask is below min_pixels
    assert ids[15, 15] == 2 and ids[0, 0] == 1 and ids[30, 30] == 1
    assert set(np.unique(ids)) == {1, 2}


def test_masks_to_id_map_filters_by_area():
    cfg = PriorsConfig(min_mask_fraction=0.01, max_mask_fraction=0.9)
    whole = np.ones((40, 40), dtype=bool)
    speck = box(40, 40, 0, 2, 0, 2)  # 4 px < 16 px
    obj = box(40, 40, 10, 30, 10, 30)
    ids = masks_to_id_map(np.stack([whole, speck, obj]), np.array([1.0, 1.0, 0.5]), cfg)
    assert set(np.unique(ids)) == {0, 1}
    assert (ids == 1).sum() == 400


def test_nms_is_fast_on_hundreds_of_masks():
    rng = np.random.default_rng(0)
    h, w, n = 480, 640, 300
    masks = np.zeros((n, h, w), dtype=bool)
    for i in range(n):
        y, x = rng.integers(0, h - 40), rng.integers(0, w - 40)
        masks[i, y : y + rng.integers(5, 40), x : x + rng.integers(5, 40)] = True
    start = time.perf_counter()
    ids = masks_to_id_map(masks, rng.random(n), PriorsConfig())
    assert time.perf_counter() - start < 10.0
    assert ids.shape == (h, w) and ids.max() > 100


def test_mask_spec_parsing():
    spec = parse_mask_spec("sam2:/ckpt/sam2.1_hiera_large.pt,configs/sam2.1/sam2.1_hiera_l.yaml")
    assert spec.kind == "sam2" and spec.path == Path("/ckpt/sam2.1_hiera_large.pt")
    assert spec.config == "configs/sam2.1/sam2.1_hiera_l.yaml"
    assert parse_mask_spec("import-gg:/d").imported
    with pytest.raises(SadgsError, match="expected sam2"):
        parse_mask_spec("sam3:/x.pt")
    assert sam2_config_for(Path("sam2.1_hiera_base_plus.pt")) == "configs/sam2.1/sam2.1_hiera_b+.yaml"
    assert sam2_config_for(Path("sam2_hiera_tiny.pt")) == "configs/sam2/sam2_hiera_t.yaml"
    with pytest.raises(SadgsError, match="config"):
        sam2_config_for(Path("my_model.pt"))


def test_missing_checkpoints_name_the_file_and_where_to_get_it(tmp_path):
    missing = tmp_path / "sam2.1_hiera_large.pt"
    with pytest.raises(SadgsError) as err:
        build_sam2_model(missing, None, "cpu")
    message = str(err.value)
    assert str(missing) in message and "sam2.1_hiera_large.pt" in message and "github.com/facebookresearch/sam2" in message
    assert "\n" not in message
    with pytest.raises(SadgsError, match="sam_vit_h_4b8939.pt"):
        build_sam_model(tmp_path / "sam_vit_h.pt", "cpu")


def test_a_missing_package_names_the_extra(tmp_path, monkeypatch):
    checkpoint = tmp_path / "sam_vit_h_4b8939.pt"
    checkpoint.write_bytes(b"")
    monkeypatch.setitem(sys.modules, "segment_anything", None)  # import fails as if not installed
    with pytest.raises(SadgsError, match=r"segment-anything.*sadgs\[sam\]"):
        build_sam_model(checkpoint, "cpu")
    sam2_checkpoint = tmp_path / "sam2.1_hiera_large.pt"
    sam2_checkpoint.write_bytes(b"")
    monkeypatch.setitem(sys.modules, "sam2", None)
    with pytest.raises(SadgsError, match=r"`sam2` package.*sadgs\[sam\]"):
        build_sam2_model(sam2_checkpoint, None, "cpu")
