"""`sadgs eval-maps`: score any method's saved relevancy maps with a published protocol (neutral scoring)."""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Optional

from sadgs.config import ProtocolName


@dataclass
class EvalMapsCommand:
    """Score relevancy maps saved as MAPS/<frame stem>/<category>.npy (float32 H×W, or L×H×W for L levels).

    Protocols: lerf-ovs, lerf-ovs-v2, mip360-gags (LABELS = folder of frame_*.json), 3d-ovs, 3d-ovs-v2
    (LABELS = 3D-OVS scene or its segmentations/ folder; masks are resized to the maps' size). For 3d-ovs the
    maps are per-class scores that are argmax-ed over the sorted classes."""

    protocol: ProtocolName
    """The published protocol to score with (see docs/evaluation.md)."""
    maps: Path
    """Folder of <frame stem>/<category>.npy relevancy maps (frame stem = frame_00006 or the 3D-OVS folder, 03)."""
    labels: Path
    """LERF-OVS label folder (frame_*.json) or 3D-OVS scene folder."""
    out: Optional[Path] = None
    """JSON with per-frame, per-query IoU and hit and the totals (default: MAPS/eval_<protocol>.json)."""
    missing: Literal["error", "zero"] = "error"
    """A labelled (frame, category) without a map: refuse (`error`) or score it IoU 0 and a miss (`zero`)."""

    def run(self) -> int:
        from sadgs.evaluation.protocols import get_protocol, read_protocol_labels, score_frames
        from sadgs.evaluation.report import category_table, summary_table
        from sadgs.errors import input_error
        from sadgs.io import write_json

        protocol = get_protocol(self.protocol)
        if not self.maps.is_dir():
            raise input_error(self.maps, "maps folder not found", "pass the folder holding <frame stem>/<category>.npy")
        size = _maps_size(self.maps) if protocol.labels != "lerf" else None
        frames = read_protocol_labels(protocol, self.labels, size)
        absent = [self.maps / f.name / f"{c}.npy" for f in frames for c in f.categories
                  if not (self.maps / f.name / f"{c}.npy").is_file()]
        if absent and self.missing == "error":
            others = f"; {len(absent) - 1} more missing" if len(absent) > 1 else ""
            raise input_error(absent[0], f"no relevancy map for a labelled (frame, query){others}",
                              "save it, or pass --missing zero to score missing maps as IoU 0 and a miss")
        if absent:
            shown = ", ".join(str(p) for p in absent[:3]) + (f" and {len(absent) - 3} more" if len(absent) > 3 else "")
            print(f"sadgs: warning: {len(absent)} labelled map(s) missing, scored as IoU 0 and a miss: {shown}", file=sys.stderr)
        result = score_frames(protocol, frames, load_map_for(self.maps))
        out = self.out or self.maps / f"eval_{protocol.name}.json"
        write_json(out, {"protocol": protocol.name, "description": protocol.summary, "maps": self.maps.resolve(),
                         "labels": self.labels.resolve(), **result.to_dict()})
        print(summary_table([result]))
        print(category_table(result))
        print(f"wrote {out}")
        return 0


def _maps_size(maps: Path) -> tuple[int, int]:
    """(height, width) of the first saved map: 3D-OVS masks are resized to the render size, as both peers do."""
    import numpy as np

    from sadgs.errors import input_error

    first = next(iter(sorted(maps.glob("*/*.npy"))), None)
    if first is None:
        raise input_error(maps, "no <frame stem>/<category>.npy maps", "save one float32 H×W map per labelled (frame, category)")
    try:
        shape = np.load(first, mmap_mode="r").shape
    except (ValueError, OSError) as exc:
        raise input_error(first, f"not a readable .npy array ({exc})", "re-save it with numpy.save") from None
    if len(shape) not in (2, 3):
        raise input_error(first, f"map shape {shape} is neither H×W nor L×H×W")
    return int(shape[-2]), int(shape[-1])


def load_map_for(maps: Path):
    """`maps_for` for `score_frames`: MAPS/<frame>/<category>.npy checked against the label size; None if absent."""
    import numpy as np

    from sadgs.errors import input_error

    def maps_for(frame, category: str):
        path = maps / frame.name / f"{category}.npy"
        if not path.is_file():
            return None
        try:
            array = np.load(path, allow_pickle=False)
        except (ValueError, OSError, EOFError) as exc:
            raise input_error(path, f"not a readable .npy array ({exc})", "re-save it with numpy.save") from None
        if array.ndim not in (2, 3) or array.shape[-2:] != (frame.height, frame.width):
            raise input_error(path, f"map shape {array.shape} does not match the label size {frame.height}×{frame.width}",
                              "render at the label resolution (H×W or L×H×W)")
        if not np.issubdtype(array.dtype, np.floating):
            raise input_error(path, f"map dtype {array.dtype} is not floating point", "save relevancy as float32")
        return array

    return maps_for
