"""Track association on synthetic mask sequences (merge, new, retire, re-entry), frame order, imports."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from sadgs.errors import SadgsError
from sadgs.priors.formats import read_track_mask
from sadgs.priors.masks import grid_iou, mask_grid
from sadgs.priors.tracking import TrackBook, compact_tracks, frame_order, id_maps, import_tracks, track

H, W = 40, 60


def square(y, x, s=10):
    m = np.zeros((H, W), dtype=bool)
    if y is not None:
        m[max(0, y) : y + s, max(0, x) : x + s] = True
    return m


class Scene:
    """Ground-truth objects per frame; a detector that sees some of them, a perfect propagator."""

    def __init__(self, objects: dict[str, list[np.ndarray]], detected: dict[str, set[int]] | None = None):
        self.objects = objects
        self.n = len(next(iter(objects.values())))
        self.detected = detected or {}

    def detect(self, t):
        return [m[t] for name, m in self.objects.items() if m[t].any() and t in self.detected.get(name, range(self.n))]

    def _which(self, t, mask):
        names = list(self.objects)
        grids = mask_grid(np.stack([self.objects[k][t] for k in names]), 64)
        iou = grid_iou(mask_grid(mask[None], 64), grids)[0]
        return names[int(np.argmax(iou))]

    def propagate(self, start, masks, n):
        out = []
        followed = {i: self._which(start, m) for i, m in masks.items()}
        for t in range(start + 1, start + n + 1):
            out.append({i: self.objects[name][t] for i, name in followed.items() if self.objects[name][t].any()})
        return out


def run(scene, k=5, **book):
    tb = TrackBook(grid_resolution=64, **book)
    frames = track(scene.n, scene.detect, scene.propagate, tb, k)
    return id_maps(frames, (H, W)), tb


def test_a_moving_object_keeps_one_id_through_merges():
    scene = Scene({"cup": [square(10, 2 + 3 * t) for t in range(12)]})
    maps, book = run(scene)
    assert all(set(np.unique(m)) == {0, 1} for m in maps)
    kinds = [e[1] for e in book.events]
    assert kinds.count("new") == 1 and kinds.count("merge") == 2  # detection frames 5 and 10


def test_an_object_appearing_later_starts_a_new_track():
    scene = Scene({"a": [square(5, 5)] * 11, "b": [square(None, 0)] * 5 + [square(25, 40)] * 6})
    maps, _ = run(scene)
    assert set(np.unique(maps[4])) == {0, 1}
    assert set(np.unique(maps[5])) == {0, 1, 2} and maps[5][27, 42] == 2 and maps[10][27, 42] == 2


def test_a_vanished_track_is_retired():
    scene = Scene({"a": [square(5, 5)] * 7 + [square(None, 0)] * 5})
    maps, book = run(scene)
    assert maps[6].max() == 1 and all(m.max() == 0 for m in maps[7:])
    assert (7, "retire", 1) in book.events


def test_a_track_no_detection_confirms_is_retired_after_max_missed():
    # the propagation keeps a mask the detector never sees again (drift onto a non-object)
    scene = Scene({"a": [square(5, 5)] * 16}, detected={"a": {0}})
    maps, book = run(scene, max_missed_detections=2)
    assert maps[9].max() == 1 and maps[10].max() == 0  # missed at 5, retired at the second miss (10)
    assert (10, "retire", 1) in book.events


@pytest.mark.parametrize("reentry, expected", [(True, 1), (False, 3)])
def test_reentry_gives_a_returning_object_its_old_id(reentry, expected):
    present = [square(5, 5)] * 3 + [square(None, 0)] * 7 + [square(6, 6)] * 3
    scene = Scene({"a": present, "b": [square(25, 40)] * 13})
    maps, book = run(scene, reentry=reentry)
    assert maps[2][10, 10] == 1 and maps[5][10, 10] == 0
    assert maps[10][10, 10] == expected and maps[12][10, 10] == expected
    assert maps[10][27, 42] == 2
    assert ("reenter" in [e[1] for e in book.events]) == reentry


def test_overlapping_propagations_put_the_smaller_mask_on_top():
    big, small = square(0, 0, 30), square(5, 5, 5)
    book = TrackBook(grid_resolution=64)
    out = book.update(0, {}, [big, small])
    assert out[2].sum() == 25 and out[1].sum() == 900 - 25


def test_frame_order_keeps_a_video_and_chains_unordered_photos():
    line = np.stack([np.array([t, 0.0, 0.0]) for t in range(10)])
    assert frame_order(line, 5.0) == (list(range(10)), True)
    shuffled = line[[0, 7, 2, 9, 4, 1, 6, 3, 8, 5]]
    order, is_video = frame_order(shuffled, 5.0)
    assert not is_video and order[0] == 0
    assert np.allclose(shuffled[order][:, 0], np.arange(10))  # the chain walks along the line
    jumped = line.copy()
    jumped[5:] += [100.0, 0.0, 0.0]  # two recordings: one jump of 100 steps
    assert frame_order(jumped, 5.0)[1] is False


def test_compact_tracks_renumbers_consistently_by_first_appearance():
    a = np.array([[0, 700000], [300, 300]], dtype=np.int64)
    b = np.array([[5, 700000], [0, 0]], dtype=np.int64)
    maps, mapping = compact_tracks([a, b])
    assert mapping == {700000: 1, 300: 2, 5: 3}
    assert maps[0].tolist() == [[0, 1], [2, 2]] and maps[1].tolist() == [[3, 1], [0, 0]]


def _deva_png(path, ids):
    rgb = np.stack([ids % 256, (ids // 256) % 256, ids // 65536], axis=-1).astype(np.uint8)
    Image.fromarray(rgb, mode="RGB").save(path)


def test_import_deva_rgb_ids(tmp_path):
    (tmp_path / "Annotations").mkdir()
    first = np.zeros((H, W), dtype=np.int64)
    first[:10, :10] = 123456
    first[20:, 30:] = 300
    second = np.zeros((H, W), dtype=np.int64)
    second[20:, 30:] = 300
    _deva_png(tmp_path / "Annotations" / "001.png", first)
    _deva_png(tmp_path / "Annotations" / "002.png", second)
    maps, mapping = import_tracks(tmp_path, "import-deva", ["001", "002"], [(W, H), (W, H)])
    assert mapping == {123456: 1, 300: 2}
    assert maps[0][0, 0] == 1 and maps[0][30, 40] == 2 and maps[1][30, 40] == 2 and maps[1].max() == 2


def test_import_gg_keeps_ids_and_resizes_with_a_warning(tmp_path):
    small = np.zeros((H // 2, W // 2), dtype=np.uint8)
    small[2:6, 3:9] = 7
    Image.fromarray(small).save(tmp_path / "a.png")
    with pytest.warns(UserWarning, match="resized with nearest-neighbour"):
        maps, mapping = import_tracks(tmp_path, "import-gg", ["a"], [(W, H)])
    assert maps[0].shape == (H, W) and set(np.unique(maps[0])) == {0, 7} and (maps[0] == 7).sum() == 96
    assert mapping == {7: 7}
    assert read_track_mask(tmp_path / "a.png").dtype == np.int32


def test_import_rejects_masks_matching_no_image_size_and_missing_files(tmp_path):
    Image.fromarray(np.zeros((H, H), dtype=np.uint8)).save(tmp_path / "a.png")
    with pytest.raises(SadgsError, match="matches no image size") as err:
        import_tracks(tmp_path, "import-gg", ["a"], [(W, H)])
    assert "\n" not in str(err.value)
    with pytest.raises(SadgsError, match="no tracked mask"):
        import_tracks(tmp_path, "import-gg", ["b"], [(W, H)])
    with pytest.raises(SadgsError, match="mask folder not found"):
        import_tracks(tmp_path / "nope", "import-gg", ["a"], [(W, H)])
