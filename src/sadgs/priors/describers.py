"""Per-track descriptions: representative views, outlined crops, a VLM's short noun phrase per view.

Backends (`PriorsConfig.describer`):
  - `qwen3-vl:<path>`  local Qwen3-VL weights through transformers;
  - `openai:<base_url>` any OpenAI-compatible chat-completions server (vLLM, Ollama, LM Studio);
  - `file:<json>`      descriptions written by hand, in the descriptions file format.
Every VLM answer is cached on disk under a hash of (backend, model, prompt, temperature, image bytes),
so a rerun asks nothing. A malformed answer is logged and its view skipped; a server that never answers
raises after the retries, before anything is written.
"""

from __future__ import annotations

import base64
import hashlib
import io
import json
import os
import re
import socket
import time
import urllib.error
import urllib.request
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Protocol, Sequence

import numpy as np

from sadgs.config import PriorsConfig
from sadgs.errors import SadgsError, input_error
from sadgs.io import read_json, write_json

if TYPE_CHECKING:
    import torch

PREFLIGHT_TIMEOUT_S = 5.0
"""How long the check before a run waits for an OpenAI-compatible server's model list."""
QWEN3_VL_TRANSFORMERS = (4, 57)
"""The first transformers release with Qwen3-VL."""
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


# ---- backends ---------------------------------------------------------------------------------------


class VisionDescriber(Protocol):
    backend: str
    model: str

    def ask(self, image_png: bytes, prompt: str, temperature: float) -> Any:
        """The raw answer (normally text) for one image."""


def _headers(api_key: str) -> dict[str, str]:
    headers = {"Content-Type": "application/json"}
    if api_key:
        headers["Authorization"] = f"Bearer {api_key}"
    return headers


def first_listed_model(listing: Any, url: str) -> str:
    """The first model of an OpenAI-compatible `/models` answer: the one a server without a named model serves."""
    try:
        return str(listing["data"][0]["id"])
    except (TypeError, KeyError, IndexError):
        raise SadgsError(f"{url}: cannot tell which model to use (pass --priors.vlm-model or set SADGS_VLM_MODEL)") from None


def check_openai_server(base_url: str, cfg: PriorsConfig) -> None:
    """One GET `<base_url>/models` with a short timeout, so that a server that is down, or a wrong URL,
    fails before any long work rather than after the retries of the first description."""
    url = f"{base_url.rstrip('/')}/models"
    request = urllib.request.Request(url, headers=_headers(os.environ.get("OPENAI_API_KEY", "")))
    try:
        with urllib.request.urlopen(request, timeout=min(cfg.timeout_s, PREFLIGHT_TIMEOUT_S)) as response:
            body = response.read()
    except urllib.error.HTTPError as exc:
        raise input_error(url, f"HTTP {exc.code}", "check the URL (most servers want it to end in /v1) and OPENAI_API_KEY") from None
    except (urllib.error.URLError, socket.timeout, TimeoutError, ConnectionError) as exc:
        reason = str(getattr(exc, "reason", exc)) or type(exc).__name__
        raise input_error(
            url, f"no answer ({reason})", "start the server, e.g. `vllm serve Qwen/Qwen3-VL-8B-Instruct --port 8000`, or check the URL"
        ) from None
    try:
        listing = json.loads(body)
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise input_error(url, "answers, but not with JSON: not an OpenAI-compatible server", "check the URL") from None
    if not (cfg.vlm_model or os.environ.get("SADGS_VLM_MODEL")):
        first_listed_model(listing, url)


class OpenAIDescriber:
    """Any OpenAI-compatible /chat/completions server, through urllib; retries with exponential backoff."""

    backend = "openai"

    def __init__(self, base_url: str, cfg: PriorsConfig, model: str | None = None, api_key: str | None = None):
        self.base_url = base_url.rstrip("/")
        self.cfg = cfg
        self.api_key = api_key if api_key is not None else os.environ.get("OPENAI_API_KEY", "")
        self.model = model or cfg.vlm_model or os.environ.get("SADGS_VLM_MODEL") or self._first_model()

    def _request(self, path: str, payload: dict | None) -> Any:
        url = f"{self.base_url}{path}"
        data = None if payload is None else json.dumps(payload).encode("utf-8")
        last = ""
        for attempt in range(self.cfg.max_retries + 1):
            if attempt:
                time.sleep(self.cfg.backoff_s * 2 ** (attempt - 1))
            request = urllib.request.Request(url, data=data, headers=_headers(self.api_key), method="GET" if data is None else "POST")
            try:
                with urllib.request.urlopen(request, timeout=self.cfg.timeout_s) as response:
                    body = response.read()
            except urllib.error.HTTPError as exc:
                if exc.code >= 500:
                    last = f"HTTP {exc.code}"
                    continue
                detail = exc.read()[:200].decode("utf-8", "replace")
                raise SadgsError(f"{url}: HTTP {exc.code} {detail.strip()} (check the URL, model name and OPENAI_API_KEY)") from None
            except (urllib.error.URLError, socket.timeout, TimeoutError, ConnectionError) as exc:
                last = str(getattr(exc, "reason", exc)) or type(exc).__name__
                continue
            try:
                return json.loads(body)
            except json.JSONDecodeError:
                return body.decode("utf-8", "replace")
        raise SadgsError(
            f"{url}: no answer after {self.cfg.max_retries + 1} attempts ({last}); is the server running? "
            "(raise --priors.timeout-s / --priors.max-retries for a slow server)"
        )

    def _first_model(self) -> str:
        return first_listed_model(self._request("/models", None), f"{self.base_url}/models")

    def ask(self, image_png: bytes, prompt: str, temperature: float) -> Any:
        url = "data:image/png;base64," + base64.b64encode(image_png).decode("ascii")
        payload = {
            "model": self.model,
            "temperature": temperature,
            "max_tokens": self.cfg.max_new_tokens,
            "messages": [
                {
                    "role": "user",
                    "content": [{"type": "image_url", "image_url": {"url": url}}, {"type": "text", "text": prompt}],
                }
            ],
        }
        answer = self._request("/chat/completions", payload)
        try:
            content = answer["choices"][0]["message"]["content"]
        except (TypeError, KeyError, IndexError):
            return answer if not isinstance(answer, str) else {"unparsed": answer[:200]}
        if isinstance(content, list) and all(isinstance(p, dict) and isinstance(p.get("text"), str) for p in content):
            return "".join(p["text"] for p in content)  # servers that answer in content parts
        return content


def check_qwen_folder(path: Path) -> None:
    """Check a Qwen3-VL folder without loading it: its config.json parses and names a Qwen3-VL model, weights
    lie next to it, and the installed transformers knows the architecture."""
    config_path = path / "config.json"
    if not config_path.is_file():
        raise input_error(path, "no Qwen3-VL weights here (config.json missing)",
                          "download e.g. Qwen/Qwen3-VL-8B-Instruct to this folder, or pass --priors.describer qwen3-vl:<model dir>")
    config = read_json(config_path)
    model_type = config.get("model_type") if isinstance(config, dict) else None
    if model_type != "qwen3_vl":
        raise input_error(
            config_path, f"model_type {model_type!r} is not a Qwen3-VL model ('qwen3_vl')", "give a Qwen3-VL folder, e.g. Qwen/Qwen3-VL-8B-Instruct"
        )
    if not any(path.glob("*.safetensors")):
        raise input_error(path, "no *.safetensors weights next to config.json", "finish the download into this folder")
    from importlib.metadata import PackageNotFoundError, version

    try:
        installed = version("transformers")
    except PackageNotFoundError:
        installed = None
    if installed is None or tuple(int(n) for n in re.findall(r"\d+", installed)[:2]) < QWEN3_VL_TRANSFORMERS:
        wanted = ".".join(map(str, QWEN3_VL_TRANSFORMERS))
        raise SadgsError(f"qwen3-vl descriptions need transformers >= {wanted} (found {installed or 'none'}; pip install 'sadgs[vlm]')")


class QwenVLDescriber:
    """Local Qwen3-VL weights through transformers (`Qwen3VLForConditionalGeneration` + `AutoProcessor`)."""

    backend = "qwen3-vl"

    def __init__(self, path: Path, cfg: PriorsConfig, device: torch.device | str):
        """Load the weights onto `device` (the runtime's): bfloat16 on CUDA, float32 on the CPU."""
        path = Path(path).expanduser()
        check_qwen_folder(path)
        import torch
        from transformers import AutoProcessor, Qwen3VLForConditionalGeneration

        self.cfg = cfg
        self.model = path.name
        self.device = torch.device(device)
        dtype = torch.bfloat16 if self.device.type == "cuda" else torch.float32
        self.processor = AutoProcessor.from_pretrained(str(path))
        self.net = Qwen3VLForConditionalGeneration.from_pretrained(str(path), dtype=dtype).to(self.device).eval()

    def ask(self, image_png: bytes, prompt: str, temperature: float) -> Any:
        import torch
        from PIL import Image

        image = Image.open(io.BytesIO(image_png)).convert("RGB")
        messages = [{"role": "user", "content": [{"type": "image", "image": image}, {"type": "text", "text": prompt}]}]
        inputs = self.processor.apply_chat_template(
            messages, tokenize=True, add_generation_prompt=True, return_dict=True, return_tensors="pt"
        ).to(self.device)
        sampling = {"do_sample": True, "temperature": temperature} if temperature > 0 else {"do_sample": False}
        with torch.inference_mode():
            generated = self.net.generate(**inputs, max_new_tokens=self.cfg.max_new_tokens, **sampling)
        new_tokens = generated[:, inputs["input_ids"].shape[1] :]
        return self.processor.batch_decode(new_tokens, skip_special_tokens=True)[0]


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


@dataclass
class DescriberSpec:
    kind: str
    """`qwen3-vl`, `openai` or `file`."""
    target: str

    def __str__(self) -> str:
        """The spec as `--priors.describer` takes it (what a run's config.json records)."""
        return f"{self.kind}:{self.target}"


def parse_describer_spec(spec: str) -> DescriberSpec:
    kind, _, target = spec.partition(":")
    if kind not in ("qwen3-vl", "openai", "file") or not target:
        raise SadgsError(f"--priors.describer {spec!r}: expected qwen3-vl:<path>, openai:<base_url> or file:<json>")
    if kind == "openai" and not target.startswith(("http://", "https://")):
        raise SadgsError(
            f"--priors.describer {spec!r}: the server's base URL starts with http:// or https:// (e.g. openai:http://localhost:8000/v1)"
        )
    return DescriberSpec(kind, target)


def build_describer(spec: DescriberSpec, cfg: PriorsConfig, device: torch.device | str) -> VisionDescriber:
    """The VLM backend of a spec; a local model runs on `device` (the runtime's)."""
    if spec.kind == "openai":
        return OpenAIDescriber(spec.target, cfg)
    if spec.kind == "qwen3-vl":
        return QwenVLDescriber(Path(spec.target), cfg, device)
    raise ValueError(f"{spec.kind} is not a VLM backend")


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
