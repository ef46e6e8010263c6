"""Evaluation labels: LERF-OVS label files (`label/<scene>/frame_XXXXX.json`, which LangSplat, GAGS and
LangSplatV2 also use for Mip-NeRF360-OVS) and the 3D-OVS `segmentations/` layout.

LERF-OVS schema (the keys the peers' code reads): {"info": {"name", "height", "width"},
"objects": [{"category", "bbox": [x1, y1, x2, y2], "segmentation": [[x, y], ...]}]}. Other keys are
ignored: the real files are labelme exports whose extra keys no evaluation reads.

3D-OVS layout: `<scene>/segmentations/classes.txt` (one class per line) and
`<scene>/segmentations/<NN>/<class>.png` (0/255 mask per class, NN = camera index).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Sequence

import numpy as np

from sadgs.errors import input_error
from sadgs.io import write_json

Ovs3dStyle = Literal["ovs", "langsplat-v2"]
"""How a 3D-OVS mask PNG is read. `ovs` (3D-OVS `dataLoader/llff.py`): PIL greyscale, PIL NEAREST resize,
`(png / 255).astype(int8)`, so only 255 counts. `langsplat-v2` (LangSplatV2 `eval_3d_ovs.py`): OpenCV
colour read, channel 0, OpenCV INTER_NEAREST resize, any non-zero value counts."""


@dataclass
class CategoryLabel:
    """One query's ground truth in one frame: the OR of its objects' masks and all their boxes."""

    mask: np.ndarray
    """bool H×W."""
    bboxes: np.ndarray = field(default_factory=lambda: np.zeros((0, 4), np.float64))
    """(n, 4) x1, y1, x2, y2 in pixels (corners in any order); empty for 3D-OVS."""


@dataclass
class FrameLabels:
    """The labels of one evaluation frame."""

    name: str
    """Frame stem: the JSON file stem (`frame_00006`) or the 3D-OVS folder name (`03`); maps are looked up by it."""
    index: int
    """0-based index into the scene's cameras sorted by name (LERF-OVS: N − 1 of `frame_N`; 3D-OVS: int(NN))."""
    height: int
    width: int
    categories: dict[str, CategoryLabel]
    """Query text → label, in the order of first appearance (LERF-OVS) or alphabetical (3D-OVS)."""


def label_object(category: str, polygon: Sequence[Sequence[float]], bbox: Sequence[float]) -> dict:
    return {
        "category": category,
        "bbox": [float(v) for v in bbox],
        "segmentation": [[float(x), float(y)] for x, y in polygon],
    }


def write_lerf_label(path: Path | str, image_name: str, height: int, width: int, objects: list[dict]) -> None:
    """Write one frame's label JSON atomically. `objects` come from `label_object`."""
    write_json(path, {"info": {"name": image_name, "height": int(height), "width": int(width)}, "objects": objects})


def polygon_mask(height: int, width: int, polygon: np.ndarray) -> np.ndarray:
    """Fill a polygon exactly as LangSplat's `polygon_to_mask` does (coordinates truncated to int32)."""
    import cv2

    mask = np.zeros((height, width), np.uint8)
    cv2.fillPoly(mask, [np.asarray(polygon, np.int32)], 1)
    return mask.astype(bool)


def _frame_index(path: Path, image_name: object) -> int:
    """LangSplat's rule, `int(name.split('_')[-1].split('.jpg')[0]) - 1` on `info.name`, for any extension."""
    try:
        return int(Path(str(image_name)).stem.split("_")[-1]) - 1
    except ValueError:
        raise input_error(path, f"info.name {image_name!r} is not like 'frame_00006.jpg'", "fix the label's info.name") from None


def _read_lerf_frame(path: Path) -> FrameLabels:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise input_error(path, f"not valid JSON ({exc})", "fix or regenerate the label file") from None
    info = data.get("info") if isinstance(data, dict) else None
    if not isinstance(info, dict) or not all(k in info for k in ("name", "height", "width")):
        raise input_error(path, "missing info.name/height/width", "a LERF-OVS label needs {'info': {'name', 'height', 'width'}}")
    if not isinstance(data.get("objects"), list):
        raise input_error(path, "missing 'objects' list", "a LERF-OVS label needs {'objects': [...]}")
    try:
        height, width = int(info["height"]), int(info["width"])
    except (TypeError, ValueError):
        raise input_error(path, f"info.height/width {info['height']!r}×{info['width']!r} are not integers") from None
    if height <= 0 or width <= 0:
        raise input_error(path, f"image size {width}×{height} is not positive")
    categories: dict[str, CategoryLabel] = {}
    for n, obj in enumerate(data["objects"]):
        if not isinstance(obj, dict) or not all(k in obj for k in ("category", "bbox", "segmentation")):
            raise input_error(path, f"object {n} lacks one of the keys 'category', 'bbox', 'segmentation'")
        category = obj["category"]
        if not isinstance(category, str) or not category:
            raise input_error(path, f"object {n}: category {category!r} is not a non-empty string")
        try:
            box = np.asarray(obj["bbox"], np.float64).reshape(-1, 4)
            polygon = np.asarray(obj["segmentation"], np.float64)
        except (TypeError, ValueError):
            raise input_error(path, f"object {n} ({category!r}): bbox must be 4 numbers, segmentation [[x, y], ...]") from None
        if box.shape != (1, 4) or polygon.ndim != 2 or polygon.shape[1] != 2 or len(polygon) == 0:
            raise input_error(path, f"object {n} ({category!r}): bbox must be 4 numbers, segmentation [[x, y], ...]")
        truncated = polygon.astype(np.int64)
        if not np.isfinite(polygon).all() or truncated[:, 0].min() < 0 or truncated[:, 0].max() > width \
                or truncated[:, 1].min() < 0 or truncated[:, 1].max() > height:
            raise input_error(
                path, f"object {n} ({category!r}): polygon leaves the {width}×{height} image",
                "the label was made at another resolution, or info.width/height is wrong",
            )
        mask = polygon_mask(height, width, polygon)
        if category in categories:
            previous = categories[category]
            categories[category] = CategoryLabel(previous.mask | mask, np.concatenate([previous.bboxes, box]))
        else:
            categories[category] = CategoryLabel(mask, box)
    return FrameLabels(path.stem, _frame_index(path, info["name"]), height, width, categories)


def read_lerf_labels(label_dir: Path | str) -> list[FrameLabels]:
    """Read every `frame_*.json` of a LERF-OVS (or Mip-NeRF360-OVS) label folder, sorted by file name.

    Objects sharing a category are merged as LangSplat merges them: masks OR-ed, boxes stacked."""
    label_dir = Path(label_dir)
    if not label_dir.is_dir():
        raise input_error(label_dir, "label folder not found", "pass the folder holding frame_*.json, e.g. label/<scene>")
    paths = sorted(label_dir.glob("frame_*.json"))
    if not paths:
        raise input_error(label_dir, "no frame_*.json label files", "pass the folder holding frame_*.json, e.g. label/<scene>")
    return [_read_lerf_frame(p) for p in paths]


def _segmentation_dir(path: Path) -> Path:
    if (path / "segmentations" / "classes.txt").is_file():
        return path / "segmentations"
    if (path / "classes.txt").is_file():
        return path
    if not path.is_dir():
        raise input_error(path, "3D-OVS folder not found", "pass the scene folder or its segmentations/ folder")
    raise input_error(path, "no segmentations/classes.txt", "pass a 3D-OVS scene folder or its segmentations/ folder")


def read_ovs3d_classes(path: Path | str) -> list[str]:
    """The class texts of `classes.txt`, sorted alphabetically as 3D-OVS sorts them."""
    classes_file = _segmentation_dir(Path(path)) / "classes.txt"
    classes = sorted(line.strip() for line in classes_file.read_text(encoding="utf-8").splitlines() if line.strip())
    if not classes:
        raise input_error(classes_file, "no class names", "write one class text per line")
    if len(set(classes)) != len(classes):
        raise input_error(classes_file, "a class name is listed twice")
    return classes


def _read_ovs3d_mask(path: Path, size: tuple[int, int] | None, style: Ovs3dStyle) -> np.ndarray:
    """One class mask as bool, resized to `size` = (height, width) as the chosen peer does it."""
    if style == "ovs":
        from PIL import Image, UnidentifiedImageError

        try:
            with Image.open(path) as img:
                grey = img.convert("L")
                if size is not None and grey.size != (size[1], size[0]):
                    grey = grey.resize((size[1], size[0]), Image.NEAREST)
                return (np.asarray(grey) / 255.0).astype(np.int8) == 1
        except (UnidentifiedImageError, OSError, SyntaxError) as exc:
            raise input_error(path, f"corrupt mask PNG ({exc})", "regenerate the mask") from None
    import cv2

    image = cv2.imread(str(path))
    if image is None:
        raise input_error(path, "corrupt or unreadable mask PNG", "regenerate the mask")
    channel = np.ascontiguousarray(image[:, :, 0])
    if size is not None and channel.shape != tuple(size):
        channel = cv2.resize(channel, (size[1], size[0]), interpolation=cv2.INTER_NEAREST)
    return channel != 0


def read_ovs3d_labels(path: Path | str, size: tuple[int, int] | None = None, style: Ovs3dStyle = "ovs") -> list[FrameLabels]:
    """Read a 3D-OVS scene's `segmentations/<NN>/<class>.png` masks, frames sorted by folder name.

    `size` = (height, width) of the renders: masks are resized NEAREST to it, as both peers do; None keeps the
    PNG size. Every frame must hold one PNG per class of `classes.txt`, as 3D-OVS's loader demands."""
    seg_dir = _segmentation_dir(Path(path))
    classes = read_ovs3d_classes(seg_dir)
    known = set(classes)
    folders = sorted(p for p in seg_dir.iterdir() if p.is_dir())
    if not folders:
        raise input_error(seg_dir, "no frame folders (segmentations/<NN>/)", "one folder per labelled camera index")
    frames = []
    for folder in folders:
        if not folder.name.isdigit():
            raise input_error(folder, "frame folder name is not a camera index", "name it by the 2-digit camera index, e.g. 03")
        unknown = sorted(p.stem for p in folder.glob("*.png") if p.stem not in known)
        if unknown:
            raise input_error(folder / f"{unknown[0]}.png", f"class {unknown[0]!r} is not in classes.txt", "add it to classes.txt or remove the file")
        categories: dict[str, CategoryLabel] = {}
        shape = None
        for name in classes:
            png = folder / f"{name}.png"
            if not png.is_file():
                raise input_error(png, f"mask of class {name!r} is missing", "3D-OVS needs one PNG per class in every frame folder")
            mask = _read_ovs3d_mask(png, size, style)
            if shape is not None and mask.shape != shape:
                raise input_error(png, f"mask size {mask.shape[1]}×{mask.shape[0]} differs from the frame's {shape[1]}×{shape[0]}")
            shape = mask.shape
            categories[name] = CategoryLabel(mask)
        assert shape is not None
        frames.append(FrameLabels(folder.name, int(folder.name), shape[0], shape[1], categories))
    return frames
