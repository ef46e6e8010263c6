"""LERF-OVS label files (`label/<scene>/frame_XXXXX.json`), the format LangSplat's evaluation reads.

Schema (keys the peers' code reads): {"info": {"name", "height", "width"},
"objects": [{"category", "bbox": [x1, y1, x2, y2], "segmentation": [[x, y], ...]}]}.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

from sadgs.io import write_json


def label_object(category: str, polygon: Sequence[Sequence[float]], bbox: Sequence[float]) -> dict:
    return {
        "category": category,
        "bbox": [float(v) for v in bbox],
        "segmentation": [[float(x), float(y)] for x, y in polygon],
    }


def write_lerf_label(path: Path | str, image_name: str, height: int, width: int, objects: list[dict]) -> None:
    """Write one frame's label JSON atomically. `objects` come from `label_object`."""
    write_json(path, {"info": {"name": image_name, "height": int(height), "width": int(width)}, "objects": objects})
