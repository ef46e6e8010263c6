"""Per-track descriptions, whatever answers them: representative views, outlined crops, cleaned answers, the
on-disk answer cache (a hash of backend, model, prompt, temperature and image bytes, so a rerun asks nothing)
and the loop over tracks. A malformed answer is logged and its view skipped; a server that never answers
raises after the retries, before anything is written. The backends are `vlm_openai` and `vlm_qwen`;
`describers` picks one from a `--priors.describer` spec.
"""

from __future__ import annotations

import hashlib
import io
import json
import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Protocol, Sequence

import numpy as np

from sadgs.config import PriorsConfig
from sadgs.errors import input_error
from sadgs.io import write_json

if TYPE_CHECKING:
    pass

REFUSAL_MARKERS = ("sorry", "cannot", "can't", "unable", "i am", "i'm", "there is no", "not sure", "image shows")


# ---- views and crops --------------------------------------------------------------------------------


def select_views(areas: Sequence[int], n: int, min_pixels: int = 1) -> list[int]:
    """Indices of up to n representative frames of one track, given its area per frame in tracking order:
    the visible frames are cut into n equal segments along the trajectory, largest area of each."""
    areas = np.asarray(areas)
    visible = np.flatnonzero(areas >= max(1, min_pixels))
    if len(visible) == 0 or n < 1:
        return []
    chosen = []
    for part in np.array_split(visible, min(n, len(visible))):
        chosen.append(int(part[np.argmax(areas[part])]))
    return chosen


def outlined_crop(image: np.ndarray, mask: np.ndarray, cfg: PriorsConfig):
    """The mask's box grown by `crop_context` per side, the object's contour drawn, longer side `crop_size`."""
    from PIL import Image, ImageFilter

    ys, xs = np.nonzero(mask)
    if len(ys) == 0:
        raise ValueError("empty mask")
    h, w = mask.shape
    y0, y1, x0, x1 = ys.min(), ys.max() + 1, xs.min(), xs.max() + 1
    my, mx = cfg.crop_context * (y1 - y0), cfg.crop_context * (x1 - x0)
    box = (
        int(max(0, np.floor(x0 - mx))),
        int(max(0, np.floor(y0 - my))),
        int(min(w, np.ceil(x1 + mx))),
        int(min(h, np.ceil(y1 + my))),
    )
    rgb = Image.fromarray(np.ascontiguousarray(image)).convert("RGB").crop(box)
    region = Image.fromarray((mask.astype(np.uint8) * 255)).crop(box)
    scale = cfg.crop_size / max(rgb.size)
    size = (max(1, round(rgb.size[0] * scale)), max(1, round(rgb.size[1] * scale)))
    rgb = rgb.resize(size, Image.BICUBIC)
    region = region.resize(size, Image.NEAREST)
    width = max(1, cfg.outline_width) | 1  # MaxFilter needs an odd size
    edge = region.filter(ImageFilter.FIND_EDGES).point(lambda v: 255 if v else 0).filter(ImageFilter.MaxFilter(width))
    rgb.paste(tuple(cfg.outline_color), mask=edge)
    return rgb


def png_bytes(img) -> bytes:
    buf = io.BytesIO()
    img.save(buf, format="PNG")
    return buf.getvalue()


# ---- answers ----------------------------------------------------------------------------------------


def clean_answer(answer: Any, max_words: int) -> tuple[str | None, str]:
    """(noun phrase, "") for a usable answer, else (None, why it was rejected)."""
    if not isinstance(answer, str):
        return None, f"not text ({type(answer).__name__})"
    text = answer.strip().strip("\"'`*").strip()
    text = re.sub(r"^(answer|phrase)\s*:\s*", "", text, flags=re.I).rstrip(".").strip()
    if not text:
        return None, "empty"
    if "\n" in text or re.search(r"[.!?;:]", text):
        return None, "more than one phrase"
    words = text.split()
    if len(words) > max_words:
        return None, f"too long ({len(words)} words > {max_words})"
    lowered = f" {text.lower()} "
    if any(f" {m} " in lowered or lowered.strip().startswith(m) for m in REFUSAL_MARKERS):
        return None, "not a noun phrase"
    if not re.search(r"[^\W\d_]", text):
        return None, "no letters"
    return text.lower(), ""


# ---- what a backend is ----------------------------------------------------------------------------------
class VisionDescriber(Protocol):
    backend: str
    model: str

    def ask(self, image_png: bytes, prompt: str, temperature: float) -> Any:
        """The raw answer (normally text) for one image."""


# ---- cache ------------------------------------------------------------------------------------------


@dataclass
class AnswerCache:
    """One JSON file per answer, named by the hash of everything that determines it."""

    directory: Path

    @staticmethod
    def key(backend: str, model: str, prompt: str, temperature: float, image_png: bytes) -> str:
        digest = hashlib.sha256()
        for part in (backend, model, prompt, repr(float(temperature))):
            digest.update(part.encode("utf-8") + b"\0")
        digest.update(image_png)
        return digest.hexdigest()

    def get(self, key: str) -> tuple[bool, Any]:
        path = self.directory / f"{key}.json"
        if not path.is_file():
            return False, None
        try:
            return True, json.loads(path.read_text(encoding="utf-8"))["answer"]
        except (json.JSONDecodeError, KeyError, UnicodeDecodeError):
            return False, None

    def put(self, key: str, answer: Any) -> None:
        write_json(self.directory / f"{key}.json", {"answer": answer})


# ---- describing tracks ------------------------------------------------------------------------------


@dataclass
class DescribeResult:
    tracks: dict[int, list[dict[str, str]]]
    log: list[dict[str, Any]] = field(default_factory=list)
    """Rejected answers and tracks left without descriptions."""
    asked: int = 0
    cached: int = 0


def describe_tracks(
    views: dict[int, list[tuple[str, Any]]],
    describer: VisionDescriber,
    cfg: PriorsConfig,
    cache: AnswerCache,
    progress: Callable[[int], None] | None = None,
) -> DescribeResult:
    """Ask the VLM about every (view name, outlined crop) of every track; cached, validated answers."""
    result = DescribeResult({})
    for track_id, track_views in views.items():
        entries = []
        for view_name, crop in track_views:
            image_png = png_bytes(crop)
            key = cache.key(describer.backend, describer.model, cfg.prompt, cfg.temperature, image_png)
            hit, answer = cache.get(key)
            if hit:
                result.cached += 1
            else:
                answer = describer.ask(image_png, cfg.prompt, cfg.temperature)
                cache.put(key, answer)
                result.asked += 1
            text, reason = clean_answer(answer, cfg.max_answer_words)
            if text is None:
                result.log.append({"track": track_id, "view": view_name, "answer": answer, "rejected": reason})
            else:
                entries.append({"view": view_name, "text": text})
            if progress:
                progress(1)
        if entries:
            result.tracks[track_id] = entries
        else:
            result.log.append({"track": track_id, "view": None, "answer": None, "rejected": "no usable description"})
    return result


def descriptions_from_file(path: Path, track_ids: Sequence[int], id_map: dict[int, int]) -> dict[int, list[dict[str, str]]]:
    """Hand-written descriptions for the tracks. Keys may be sadgs ids, or the ids of the imported masks
    (DEVA's long ids), translated through `id_map` (imported id → sadgs id)."""
    from sadgs.priors.formats import read_descriptions

    written = read_descriptions(path)
    known = set(track_ids)
    if id_map and set(written) - known and set(written) <= set(id_map):
        written = {id_map[k]: v for k, v in written.items()}
    unknown = sorted(set(written) - known)
    if unknown and len(unknown) == len(written):
        raise input_error(path, f"describes track ids {unknown[:5]} that the masks do not contain", "key the file by the mask ids")
    if unknown:
        # e.g. objects seen only in held-out views: nothing to train on, so they are left out
        warnings.warn(f"{path}: {len(unknown)} described tracks do not appear in the training masks (ids {unknown[:10]}); skipped")
    return {k: v for k, v in written.items() if v and k in known}
