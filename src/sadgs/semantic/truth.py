"""GSFL against ground truth, where a scene has it (the synthetic demo scene).

`DATA/ground_truth/ids/<stem>.npy` holds each pixel's true object instance (0 = background) and
`DATA/ground_truth/tracks.json` maps track ids to those instances. Over the foreground pixels Ω that the
tracker gives to an anchored track, a pixel is *right* when its track's instance is the true one and
*wrong* otherwise; GSFL *fixed* a wrong pixel when the refined label's instance is the true one, and
*broke* a right pixel when the refined label's is not. Tracker pixels on true background are wrong and
cannot be fixed (GSFL relabels only to another object); they are counted as `wrong_on_background`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sadgs.errors import input_error
from sadgs.io import read_json
from sadgs.scene.types import Camera


def _instance_of(entry: Any) -> int | None:
    """The GT instance id of one tracks.json entry: an int, or a dict with an instance-like key."""
    if isinstance(entry, int):
        return entry
    if isinstance(entry, dict):
        for key in ("instance", "instance_id", "gt_id", "id", "object_id"):
            if isinstance(entry.get(key), int):
                return int(entry[key])
    return None


def read_track_instances(path: Path) -> dict[int, int]:
    """tracks.json → {track id: GT instance id}."""
    data = read_json(path)
    tracks = data.get("tracks", data) if isinstance(data, dict) else data
    if isinstance(tracks, list):
        items = [(e.get("track", e.get("track_id")), e) for e in tracks if isinstance(e, dict)]
    elif isinstance(tracks, dict):
        items = list(tracks.items())
    else:
        items = []
    result: dict[int, int] = {}
    for key, entry in items:
        instance = _instance_of(entry)
        try:
            track = int(key)
        except (TypeError, ValueError):
            continue
        if instance is not None:
            result[track] = instance
    if not result:
        raise input_error(path, "no track → instance mapping found", "regenerate the scene with `sadgs synth`")
    return result


@dataclass
class GroundTruth:
    ids: dict[str, np.ndarray]
    """Camera name → H×W int64 true instance ids."""
    track_instance: dict[int, int]

    @classmethod
    def find(cls, data_dir: Path, cameras: list[Camera]) -> "GroundTruth | None":
        """The scene's ground truth for these cameras, or None when the scene has none."""
        root = Path(data_dir) / "ground_truth"
        tracks = root / "tracks.json"
        if not tracks.is_file() or not (root / "ids").is_dir():
            return None
        ids = {}
        for camera in cameras:
            path = root / "ids" / f"{Path(camera.name).stem}.npy"
            if not path.is_file():
                return None
            array = np.load(path).astype(np.int64)
            if array.shape != (camera.height, camera.width):
                return None  # ground truth at another resolution (e.g. a downscaled run): not comparable
            ids[camera.name] = array
        return cls(ids, read_track_instances(tracks))

    def instances_of(self, track_ids: list[int]) -> np.ndarray:
        """Instance id per anchor index (−1 when tracks.json does not know the track)."""
        return np.array([self.track_instance.get(t, -1) for t in track_ids], dtype=np.int64)


@dataclass
class TruthCounts:
    right: int = 0
    wrong: int = 0
    wrong_on_background: int = 0
    fixed: int = 0
    broken: int = 0

    def add(self, other: "TruthCounts") -> None:
        for name in self.__dataclass_fields__:
            setattr(self, name, getattr(self, name) + getattr(other, name))

    def as_dict(self) -> dict[str, float]:
        out: dict[str, float] = {k: getattr(self, k) for k in self.__dataclass_fields__}
        out["fixed_fraction"] = self.fixed / self.wrong if self.wrong else 0.0
        out["broken_fraction"] = self.broken / self.right if self.right else 0.0
        return out


def count_truth(
    tracker: np.ndarray, refined: np.ndarray, true_ids: np.ndarray, instance_of_label: np.ndarray
) -> TruthCounts:
    """Counts over P foreground pixels: tracker/refined labels are anchor indices, true_ids instances."""
    tracker_instance = instance_of_label[tracker]
    refined_instance = instance_of_label[refined]
    right = tracker_instance == true_ids
    wrong = ~right
    return TruthCounts(
        right=int(right.sum()),
        wrong=int(wrong.sum()),
        wrong_on_background=int((wrong & (true_ids == 0)).sum()),
        fixed=int((wrong & (refined_instance == true_ids)).sum()),
        broken=int((right & (refined_instance != true_ids)).sum()),
    )


@dataclass
class TruthReport:
    frames: dict[str, TruthCounts] = field(default_factory=dict)

    def total(self) -> TruthCounts:
        total = TruthCounts()
        for counts in self.frames.values():
            total.add(counts)
        return total

    def as_dict(self) -> dict[str, Any]:
        return {
            "definition": "over tracker-foreground pixels with an anchor: wrong = track's GT instance is not the pixel's; "
            "fixed = wrong and the refined label's instance is right; broken = right and the refined label's is not",
            "total": self.total().as_dict(),
            "frames": {name: c.as_dict() for name, c in sorted(self.frames.items())},
        }

    def csv(self) -> str:
        fields = list(TruthCounts.__dataclass_fields__)
        lines = ["frame," + ",".join(fields)]
        for name, counts in sorted(self.frames.items()):
            lines.append(name + "," + ",".join(str(getattr(counts, f)) for f in fields))
        total = self.total()
        lines.append("total," + ",".join(str(getattr(total, f)) for f in fields))
        return "\n".join(lines) + "\n"
