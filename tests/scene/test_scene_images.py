import numpy as np
import pytest
from PIL import Image
from helpers.scene_builders import pinhole_colmap_scene, ring_poses, write_colmap_text

from sadgs.config import DataConfig
from sadgs.errors import SadgsError
from sadgs.scene import detect_format, load_image, load_scene
from sadgs.scene.images import assign_splits, verify_image

W, H, F = 96, 72, 60.0
DISTORTION = (0.12, 0.03, 0.02, -0.015)


def pattern(x, y):
    """A smooth test image over normalised pinhole coordinates."""
    return 0.5 + 0.4 * np.sin(4 * x) * np.cos(3 * y)


def distort(x, y, k1, k2, p1, p2):
    r2 = x * x + y * y
    radial = 1 + k1 * r2 + k2 * r2 * r2
    return x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x), y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y


def pinhole_grid():
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    return (u - W / 2) / F, (v - H / 2) / F


def test_undistortion_recovers_the_pinhole_image(tmp_path):
    # The photo on disk is what an OPENCV camera sees: pixel p shows the point whose distorted projection is p.
    xd, yd = pinhole_grid()
    x, y = xd.copy(), yd.copy()
    for _ in range(30):  # invert the distortion by fixed-point iteration
        dx, dy = distort(x, y, *DISTORTION)
        x, y = x + (xd - dx), y + (yd - dy)
    photo = pattern(x, y)
    pinhole_colmap_scene(tmp_path, n=1, size=(W, H), model="OPENCV", params=[F, F, W / 2, H / 2, *DISTORTION])
    Image.fromarray(np.repeat((photo * 255).round().astype(np.uint8)[..., None], 3, axis=2)).save(tmp_path / "images" / "000.png")
    camera = load_scene(tmp_path, DataConfig()).cameras[0]
    image = load_image(camera)[..., 0]
    expected = pattern(*pinhole_grid())
    interior = (slice(8, H - 8), slice(8, W - 8))
    error = np.abs(image - expected)[interior].mean()
    untouched = np.abs(photo - expected)[interior].mean()
    assert error < 0.003 and untouched > 5 * error


def test_corrupt_image_is_caught_when_loading_the_scene(tmp_path):
    pinhole_colmap_scene(tmp_path, n=2)
    (tmp_path / "images" / "001.png").write_bytes(b"this is not a png")
    with pytest.raises(SadgsError, match=r"images/001\.png: not a readable image") as info:
        load_scene(tmp_path, DataConfig())
    assert "\n" not in str(info.value)


def test_truncated_image_is_caught_by_verify_and_load_image(tmp_path):
    pinhole_colmap_scene(tmp_path, n=2, size=(64, 48))
    path = tmp_path / "images" / "001.png"
    path.write_bytes(path.read_bytes()[: len(path.read_bytes()) // 2])
    camera = load_scene(tmp_path, DataConfig()).cameras[1]  # the header is intact
    with pytest.raises(SadgsError, match=r"001\.png: corrupt image"):
        verify_image(camera.image_path)
    with pytest.raises(SadgsError, match=r"001\.png: cannot decode image"):
        load_image(camera)


def test_missing_scene_folder_is_error(tmp_path):
    with pytest.raises(SadgsError, match=r"nowhere: scene folder not found"):
        load_scene(tmp_path / "nowhere", DataConfig())
    with pytest.raises(SadgsError, match="no poses found"):
        load_scene(tmp_path, DataConfig())


def test_missing_image_folder_is_error(tmp_path):
    write_colmap_text(tmp_path, [(1, "PINHOLE", 8, 8, [8, 8, 4, 4])], [("a.png", 1, ring_poses(1)[0])])
    with pytest.raises(SadgsError, match=r"images: image folder not found"):
        load_scene(tmp_path, DataConfig())


def test_format_detection(shared_data):
    assert detect_format(shared_data / "bird") == "colmap"
    assert detect_format(shared_data / "fern") == "llff"  # sparse/0 lacks images.bin
    assert detect_format(shared_data / "fox") == "transforms"


def test_split_every_eighth_or_explicit_list(tmp_path):
    names = [f"{i:02d}.png" for i in range(17)]
    splits = assign_splits(names, DataConfig(), tmp_path)
    assert [n for n, s in zip(names, splits) if s == "test"] == ["00.png", "08.png", "16.png"]
    splits = assign_splits(names, DataConfig(test_list=("03", "05.png")), tmp_path)
    assert [n for n, s in zip(names, splits) if s == "test"] == ["03.png", "05.png"]
    with pytest.raises(SadgsError, match="match no image"):
        assign_splits(names, DataConfig(test_list=("nope",)), tmp_path)
    assert set(assign_splits(names, DataConfig(test_every=0), tmp_path)) == {"train"}
