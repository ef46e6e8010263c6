"""LERF-OVS label JSON and 3D-OVS mask readers: hand-made labels, merging, bad input."""

import json

import cv2
import numpy as np
import pytest
from PIL import Image

from sadgs.errors import SadgsError
from sadgs.evaluation.labels import (
    label_object,
    read_lerf_labels,
    read_ovs3d_classes,
    read_ovs3d_labels,
    write_lerf_label,
)


def square(x0, y0, x1, y1):
    return [[x0, y0], [x1, y0], [x1, y1], [x0, y1]]


def test_lerf_labels_round_trip_and_merge(tmp_path):
    write_lerf_label(tmp_path / "frame_00006.json", "frame_00006.jpg", 20, 30, [
        label_object("cup", square(2, 3, 6, 8), [2, 3, 6, 8]),
        label_object("plate", square(10.7, 1.2, 14.9, 4.9), [10, 1, 14, 4]),
        label_object("cup", square(20, 10, 25, 15), [25, 15, 20, 10]),
    ])
    write_lerf_label(tmp_path / "frame_00002.json", "frame_00002.png", 20, 30, [label_object("cup", square(0, 0, 29, 19), [0, 0, 29, 19])])
    (tmp_path / "frame_00002.jpg").write_bytes(b"not read")
    frames = read_lerf_labels(tmp_path)
    assert [f.name for f in frames] == ["frame_00002", "frame_00006"]
    assert [f.index for f in frames] == [1, 5]
    frame = frames[1]
    assert (frame.height, frame.width) == (20, 30)
    assert list(frame.categories) == ["cup", "plate"]
    cup = frame.categories["cup"]
    assert cup.bboxes.shape == (2, 4)
    expected = np.zeros((20, 30), np.uint8)
    cv2.fillPoly(expected, [np.asarray(square(2, 3, 6, 8), np.int32)], 1)
    cv2.fillPoly(expected, [np.asarray(square(20, 10, 25, 15), np.int32)], 1)
    np.testing.assert_array_equal(cup.mask, expected.astype(bool))
    # float vertices are truncated like LangSplat's np.asarray(seg, np.int32): 10.7 -> 10, 4.9 -> 4
    plate = frame.categories["plate"].mask
    assert plate[1, 10] and plate[4, 14] and not plate[5, 14] and not plate[1, 15]
    assert frames[0].categories["cup"].mask.all()


def _write(path, obj):
    path.write_text(obj if isinstance(obj, str) else json.dumps(obj))


def test_lerf_labels_bad_input(tmp_path):
    with pytest.raises(SadgsError, match="label folder not found"):
        read_lerf_labels(tmp_path / "nope")
    with pytest.raises(SadgsError, match="no frame_\\*.json"):
        read_lerf_labels(tmp_path)
    bad = tmp_path / "frame_00001.json"
    _write(bad, "{not json")
    with pytest.raises(SadgsError, match="not valid JSON"):
        read_lerf_labels(tmp_path)
    info = {"name": "frame_00001.jpg", "height": 10, "width": 10}
    _write(bad, {"objects": []})
    with pytest.raises(SadgsError, match="missing info"):
        read_lerf_labels(tmp_path)
    _write(bad, {"info": info, "objects": [{"category": "cup", "bbox": [0, 0, 1, 1]}]})
    with pytest.raises(SadgsError, match="lacks one of the keys"):
        read_lerf_labels(tmp_path)
    _write(bad, {"info": info, "objects": [{"category": "cup", "bbox": [0, 0, 1], "segmentation": square(0, 0, 1, 1)}]})
    with pytest.raises(SadgsError, match="bbox must be 4 numbers"):
        read_lerf_labels(tmp_path)
    _write(bad, {"info": info, "objects": [{"category": "cup", "bbox": [0, 0, 1, 1], "segmentation": square(0, 0, 30, 5)}]})
    with pytest.raises(SadgsError, match="polygon leaves the 10×10 image"):
        read_lerf_labels(tmp_path)
    _write(bad, {"info": {**info, "name": "image.png"}, "objects": []})
    with pytest.raises(SadgsError, match="info.name"):
        read_lerf_labels(tmp_path)
    # a vertex on the far border (x = width) is accepted: fillPoly clips it
    _write(bad, {"info": info, "objects": [{"category": "cup", "bbox": [0, 0, 10, 10], "segmentation": square(0, 0, 10, 10), "id": 3}]})
    assert read_lerf_labels(tmp_path)[0].categories["cup"].mask.all()


def _ovs_scene(root, size=(16, 24)):
    seg = root / "segmentations"
    seg.mkdir(parents=True)
    (seg / "classes.txt").write_text("sofa\nbanana\n\napple\n")
    h, w = size
    for frame in ("03", "00"):
        (seg / frame).mkdir()
        for k, name in enumerate(["apple", "banana", "sofa"]):
            mask = np.zeros((h, w), np.uint8)
            mask[:, k * w // 3: (k + 1) * w // 3] = 255
            Image.fromarray(mask).save(seg / frame / f"{name}.png")
    return seg


@pytest.mark.parametrize("style", ["ovs", "langsplat-v2"])
def test_ovs3d_labels(tmp_path, style):
    seg = _ovs_scene(tmp_path)
    assert read_ovs3d_classes(tmp_path) == ["apple", "banana", "sofa"]
    frames = read_ovs3d_labels(tmp_path, style=style)
    assert [(f.name, f.index) for f in frames] == [("00", 0), ("03", 3)]
    assert list(frames[0].categories) == ["apple", "banana", "sofa"]
    assert (frames[0].height, frames[0].width) == (16, 24)
    assert frames[0].categories["banana"].mask[:, 8:16].all() and frames[0].categories["banana"].mask.sum() == 16 * 8
    small = read_ovs3d_labels(seg, size=(4, 6), style=style)
    assert small[1].categories["apple"].mask.shape == (4, 6)
    assert small[1].categories["apple"].mask[:, :2].all() and not small[1].categories["apple"].mask[:, 2:].any()


def test_ovs3d_resize_and_binarisation_follow_each_peer(tmp_path):
    seg = tmp_path / "segmentations"
    (seg / "00").mkdir(parents=True)
    (seg / "classes.txt").write_text("a\n")
    mask = np.zeros((8, 8), np.uint8)
    mask[0, 0] = 255  # PIL NEAREST samples the block centres, OpenCV the block corners
    mask[4, 4] = 128  # 3D-OVS keeps only 255; LangSplatV2 keeps any non-zero value
    Image.fromarray(mask).save(seg / "00" / "a.png")
    ovs = read_ovs3d_labels(seg, size=(2, 2), style="ovs")[0].categories["a"].mask
    v2 = read_ovs3d_labels(seg, size=(2, 2), style="langsplat-v2")[0].categories["a"].mask
    np.testing.assert_array_equal(ovs, np.array(Image.fromarray(mask).resize((2, 2), Image.NEAREST)) == 255)
    np.testing.assert_array_equal(v2, cv2.resize(mask, (2, 2), interpolation=cv2.INTER_NEAREST) != 0)
    assert not ovs.any() and v2[0, 0] and v2[1, 1]


def test_ovs3d_bad_input(tmp_path):
    with pytest.raises(SadgsError, match="3D-OVS folder not found"):
        read_ovs3d_labels(tmp_path / "nope")
    with pytest.raises(SadgsError, match="no segmentations/classes.txt"):
        read_ovs3d_labels(tmp_path)
    seg = _ovs_scene(tmp_path)
    (seg / "03" / "banana.png").unlink()
    with pytest.raises(SadgsError, match="mask of class 'banana' is missing"):
        read_ovs3d_labels(tmp_path)
    Image.fromarray(np.zeros((16, 24), np.uint8)).save(seg / "03" / "banana.png")
    Image.fromarray(np.zeros((16, 24), np.uint8)).save(seg / "03" / "pear.png")
    with pytest.raises(SadgsError, match="'pear' is not in classes.txt"):
        read_ovs3d_labels(tmp_path)
    (seg / "03" / "pear.png").unlink()
    (seg / "03" / "apple.png").write_bytes(b"garbage")
    for style in ("ovs", "langsplat-v2"):
        with pytest.raises(SadgsError, match="corrupt"):
            read_ovs3d_labels(tmp_path, style=style)
