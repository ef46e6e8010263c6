"""GSFL against ground truth, where a scene has it (the synthetic demo scene).

`DATA/ground_truth/ids/<stem>.png` (16-bit, or `.npy`) holds each pixel's true object id (0 = background)
and `DATA/ground_truth/tracks.json` (`sadgs synth`: {"tracks": {id: {"object_id", ...}}}) maps track ids
to those objects. Over the foreground pixels Ω that the
tracker gives to an anchored track, a pixel is *right* when its track's instance is the true one and
*wrong* otherwise; GSFL *fixed* a wrong pixel when the refined label's instance is the true one, and
*broke* a right pixel when the refined label's instance is not. A refined label K (the number of anchors)
is background: it fixes a wrong pixel on true background and breaks a right one. Tracker pixels on true
background are also counted as `wrong_on_background`: only the adaptive gates' background target can fix them.
Where a wrong pixel was stopped: `wrong_not_candidate` (C ≥ τ_conf, Gate 1), and among the candidates
`wrong_low_similarity` (s_k* < τ_acc, Gate 2's test) and `wrong_small_margin` (s_k* − s_(2) < δ, Gate 3's
test); the last two may overlap and are counted whether or not the gate is enabled.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional, Protocol

import numpy as np

from sadgs.errors import input_error
from sadgs.io import read_json
from sadgs.priors.formats import read_track_mask
from sadgs.scene.types import Camera

class GateTests(Protocol):
    """Which of Algorithm 1's tests each pixel passed (`gsfl.Refinement` is one): (P,) bool tensors."""

    candidates: Any
    acceptance: Any
    clear_margin: Any


def read_track_instances(path: Path) -> dict[int, int]:
    """tracks.json → {track id: GT object id}."""
    data = read_json(path)
    tracks = data.get("tracks") if isinstance(data, dict) else None
    if not isinstance(tracks, dict):
        raise input_error(path, 'expected {"tracks": {track id: {"object_id": int}}}', "regenerate the scene with `sadgs synth`")
    result: dict[int, int] = {}
    for key, entry in tracks.items():
        try:
            result[int(key)] = int(entry["object_id"])
        except (TypeError, ValueError, KeyError):
            raise input_error(path, f"track {key!r} has no integer object_id", "regenerate the scene with `sadgs synth`") from None
    return result


def _read_ids(root: Path, camera: Camera) -> np.ndarray | None:
    stem = Path(camera.name).stem
    if (root / f"{stem}.png").is_file():
        return read_track_mask(root / f"{stem}.png").astype(np.int64)
    if (root / f"{stem}.npy").is_file():
        return np.load(root / f"{stem}.npy").astype(np.int64)
    return None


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
            array = _read_ids(root / "ids", camera)
            if array is None:
                return None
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
    fixed_on_background: int = 0
    """Wrong pixels on true background relabelled to background (the adaptive gates' background target)."""
    broken: int = 0
    wrong_not_candidate: int = 0
    wrong_low_similarity: int = 0
    wrong_small_margin: int = 0

    def add(self, other: "TruthCounts") -> None:
        for name in self.__dataclass_fields__:
            setattr(self, name, getattr(self, name) + getattr(other, name))

    def as_dict(self) -> dict[str, float]:
        out: dict[str, float] = {k: getattr(self, k) for k in self.__dataclass_fields__}
        out["fixed_fraction"] = self.fixed / self.wrong if self.wrong else 0.0
        out["broken_fraction"] = self.broken / self.right if self.right else 0.0
        return out


def count_truth(
    tracker: np.ndarray,
    refined: np.ndarray,
    true_ids: np.ndarray,
    instance_of_label: np.ndarray,
    refinement: Optional[GateTests] = None,
) -> TruthCounts:
    """Counts over P foreground pixels: tracker/refined labels are anchor indices (a refined K = background),
    true_ids instances; with the refinement's gate tests, also which gate test stopped the wrong pixels."""
    with_background = np.append(instance_of_label, 0)
    tracker_instance = with_background[tracker]
    refined_instance = with_background[refined]
    right = tracker_instance == true_ids
    wrong = ~right
    counts = TruthCounts(
        right=int(right.sum()),
        wrong=int(wrong.sum()),
        wrong_on_background=int((wrong & (true_ids == 0)).sum()),
        fixed=int((wrong & (refined_instance == true_ids)).sum()),
        fixed_on_background=int((wrong & (true_ids == 0) & (refined_instance == 0)).sum()),
        broken=int((right & (refined_instance != true_ids)).sum()),
    )
    if refinement is not None:
        candidate = refinement.candidates.cpu().numpy()
        counts.wrong_not_candidate = int((wrong & ~candidate).sum())
        counts.wrong_low_similarity = int((wrong & candidate & ~refinement.acceptance.cpu().numpy()).sum())
        counts.wrong_small_margin = int((wrong & candidate & ~refinement.clear_margin.cpu().numpy()).sum())
    return counts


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
            "definition": "over tracker-foreground pixels with an anchor: wrong = track's GT object is not the pixel's; "
            "fixed = wrong and the refined label's object is right; broken = right and the refined label's is not; "
            "wrong_not_candidate: C >= tau_conf (gate 1); wrong_low_similarity: candidate with s* < tau_acc; "
            "wrong_small_margin: candidate with s* - s2 < margin",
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
