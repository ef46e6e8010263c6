"""On-disk formats of the 2D priors: tracked-mask PNGs and the descriptions file (one reader, one writer each).

Tracked masks: one PNG per image, `<image stem>.png`, pixel value = track id, 0 = background.
  - sadgs writes 16-bit greyscale PNGs (ids up to 65535);
  - Gaussian Grouping's `object_mask/` is 8-bit greyscale (ids 1..255);
  - DEVA's long-id output is RGB with id = R + 256·G + 65536·B.
`read_track_mask` reads all three.

Descriptions file (JSON), the VLM's answers per track:
    {"format": "sadgs-descriptions/1",
     "tracks": {"<track id>": [{"view": "<image name>", "text": "<short noun phrase>"}, ...]}}
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image, UnidentifiedImageError

from sadgs.errors import input_error
from sadgs.io import atomic_path, read_json, write_json

DESCRIPTIONS_FORMAT = "sadgs-descriptions/1"


def read_track_mask(path: Path | str) -> np.ndarray:
    """Read a tracked-mask PNG (16-bit, 8-bit, or DEVA RGB) as an int32 H×W array of track ids."""
    path = Path(path)
    if not path.is_file():
        raise input_error(path, "mask file not found")
    try:
        with Image.open(path) as img:
            img.load()
            if img.mode in ("RGB", "RGBA"):
                rgb = np.asarray(img.convert("RGB"), dtype=np.int64)
                return (rgb[..., 0] + 256 * rgb[..., 1] + 65536 * rgb[..., 2]).astype(np.int32)
            if img.mode == "P":
                raise input_error(path, "palette PNG masks are not id masks", "save ids as 8/16-bit greyscale or DEVA RGB")
            return np.asarray(img).astype(np.int32)
    except (UnidentifiedImageError, OSError, SyntaxError) as exc:
        raise input_error(path, f"corrupt mask PNG ({exc})", "regenerate the masks") from None


def write_track_mask(path: Path | str, ids: np.ndarray, bits: int = 16) -> None:
    """Write track ids as an 8- or 16-bit greyscale PNG, atomically."""
    ids = np.asarray(ids)
    if ids.ndim != 2:
        raise ValueError(f"track mask must be H×W, got shape {ids.shape}")
    if ids.min(initial=0) < 0 or ids.max(initial=0) >= (1 << bits):
        raise ValueError(f"track ids must lie in [0, {1 << bits}) for a {bits}-bit mask")
    dtype = np.uint8 if bits == 8 else np.uint16
    with atomic_path(path) as tmp:
        Image.fromarray(ids.astype(dtype)).save(tmp, format="PNG")


def read_descriptions(path: Path | str) -> dict[int, list[dict[str, str]]]:
    """Read the descriptions file: track id → list of {"view", "text"}."""
    path = Path(path)
    data = read_json(path)
    if not isinstance(data, dict) or not isinstance(data.get("tracks"), dict):
        expected = f'{{"format": "{DESCRIPTIONS_FORMAT}", "tracks": {{id: [{{"view", "text"}}]}}}}'
        raise input_error(path, f"not a descriptions file (expected {expected})")
    if data.get("format") != DESCRIPTIONS_FORMAT:
        raise input_error(
            path, f"format {data.get('format')!r} is not {DESCRIPTIONS_FORMAT!r}", f'add "format": "{DESCRIPTIONS_FORMAT}" to the file'
        )
    tracks: dict[int, list[dict[str, str]]] = {}
    for key, entries in data["tracks"].items():
        try:
            track_id = int(key)
        except ValueError:
            raise input_error(path, f"track id {key!r} is not an integer") from None
        if track_id <= 0:
            raise input_error(path, f"track id {track_id} must be positive (0 is background)")
        if not isinstance(entries, list) or not all(
            isinstance(e, dict) and isinstance(e.get("text"), str) and isinstance(e.get("view"), str) for e in entries
        ):
            raise input_error(path, f"track {track_id}: expected a list of {{\"view\": str, \"text\": str}}")
        tracks[track_id] = [{"view": e["view"], "text": e["text"]} for e in entries]
    return tracks


def write_descriptions(path: Path | str, tracks: dict[int, list[dict[str, str]]]) -> None:
    """Write the descriptions file (atomically, so an interrupted stage never leaves half a file)."""
    write_json(
        path,
        {
            "format": DESCRIPTIONS_FORMAT,
            "tracks": {str(k): [{"view": e["view"], "text": e["text"]} for e in v] for k, v in sorted(tracks.items())},
        },
    )
