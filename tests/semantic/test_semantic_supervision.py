"""Mask ↔ anchor matching, per-view targets and the bad-input rules of the semantic stage."""

from pathlib import Path

import numpy as np
import pytest

from sadgs.errors import SadgsError
from sadgs.priors.formats import write_track_mask
from sadgs.scene.types import Camera
from sadgs.semantic.supervision import BACKGROUND, SadgsWarning, build_label_maps, per_view_texts, read_masks


def camera(name, w=4, h=3):
    return Camera(name, np.eye(3), np.eye(4), w, h, Path(name))


def test_masks_are_read_per_camera_and_checked_for_size(tmp_path):
    write_track_mask(tmp_path / "a.png", np.array([[0, 1, 2, 2]] * 3))
    masks = read_masks(tmp_path, [camera("a.jpg")])
    assert masks["a.jpg"].tolist() == [[0, 1, 2, 2]] * 3
    with pytest.raises(SadgsError, match=r"a\.png: mask is 4×3 but camera a\.jpg is 8×6"):
        read_masks(tmp_path, [camera("a.jpg", 8, 6)])
    with pytest.raises(SadgsError, match=r"b\.png: no tracked mask for view b\.jpg"):
        read_masks(tmp_path, [camera("b.jpg")])


def test_unanchored_mask_ids_become_background_with_a_warning():
    masks = {"a": np.array([[0, 3, 5, 7]]), "b": np.array([[5, 5, 9, 0]])}
    with pytest.warns(SadgsWarning, match=r"mask ids \[7, 9\] have no anchor"):
        maps = build_label_maps(masks, [5, 3], "anchors.json")
    assert maps.track_ids == [5, 3] and maps.anchor_rows == [0, 1]
    assert maps.labels["a"].tolist() == [[BACKGROUND, 1, 0, BACKGROUND]]
    assert maps.labels["b"].tolist() == [[0, 0, BACKGROUND, BACKGROUND]]
    assert maps.unanchored_ids == [7, 9]


def test_anchor_absent_from_every_mask_is_ignored_with_a_warning():
    with pytest.warns(SadgsWarning, match=r"track ids \[4\] have no pixel"):
        maps = build_label_maps({"a": np.array([[1, 2]])}, [1, 4, 2], "anchors.json")
    assert maps.track_ids == [1, 2] and maps.anchor_rows == [0, 2] and maps.unused_ids == [4]
    assert maps.labels["a"].tolist() == [[0, 1]]


def test_no_shared_id_at_all_is_an_error():
    with pytest.raises(SadgsError, match="no anchor id occurs in any training mask"):
        build_label_maps({"a": np.array([[1, 2]])}, [8], "anchors.json")


def test_per_view_texts_fall_back_to_the_nearest_described_view():
    cams = [camera(f"{i:02d}.png") for i in range(6)]
    descriptions = {
        1: [{"view": "01.png", "text": "mug"}, {"view": "04", "text": "cup"}, {"view": "04.png", "text": "red cup"}],
        2: [{"view": "05.png", "text": "plant"}, {"view": "zz.png", "text": "lost"}],
    }
    with pytest.warns(SadgsWarning, match="zz.png"):
        table = per_view_texts(descriptions, [1, 2], cams, "descriptions.json")
    track1 = [table[v][0] for v in range(6)]
    # views 0,1,2 → view 1 (view 2 is 1 from view 1 and 2 from view 4); 3,4,5 → view 4
    assert track1 == [["mug"], ["mug"], ["mug"], ["cup", "red cup"], ["cup", "red cup"], ["cup", "red cup"]]
    assert all(table[v][1] == ["plant"] for v in range(6))


def test_per_view_tie_goes_to_the_earlier_view():
    cams = [camera(f"{i}.png") for i in range(3)]
    table = per_view_texts({1: [{"view": "0.png", "text": "a"}, {"view": "2.png", "text": "b"}]}, [1], cams, "d")
    assert [table[v][0] for v in range(3)] == [["a"], ["a"], ["b"]]


def test_track_described_only_outside_the_scene_is_an_error():
    with pytest.warns(SadgsWarning), pytest.raises(SadgsError, match="track 1 has no description of a view in the scene"):
        per_view_texts({1: [{"view": "x.png", "text": "a"}]}, [1], [camera("0.png")], "descriptions.json")
