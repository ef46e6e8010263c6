"""Descriptions from any OpenAI-compatible chat-completions server (vLLM, Ollama, LM Studio): `openai:<base_url>`."""

from __future__ import annotations

import base64
import json
import os
import socket
import time
import urllib.error
import urllib.request
from typing import TYPE_CHECKING, Any


from sadgs.config import PriorsConfig
from sadgs.errors import SadgsError, input_error

if TYPE_CHECKING:
    pass


PREFLIGHT_TIMEOUT_S = 5.0
"""How long the check before a run waits for an OpenAI-compatible server's model list."""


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


