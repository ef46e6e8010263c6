"""Views, crops, answer validation, the answer cache and the OpenAI-compatible backend against a local server."""

from __future__ import annotations

import json
import os
import signal
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import numpy as np
import pytest

from sadgs.config import PriorsConfig
from sadgs.errors import SadgsError
from sadgs.priors.describe import (
    AnswerCache,
    clean_answer,
    describe_tracks,
    descriptions_from_file,
    outlined_crop,
    select_views,
)
from sadgs.priors.vlm_openai import OpenAIDescriber
from sadgs.priors.formats import write_descriptions


class FakeVLM:
    """A chat-completions server whose answers are scripted per request (text, status code, a stall, or a
    Ctrl-C of the client's process);
    GET /models lists `models` without taking a scripted answer."""

    def __init__(self, script, models=("fake-vl",)):
        self.script = list(script)
        self.models = list(models)
        self.requests = []
        server = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args):
                pass

            def _answer(self, body):
                step = server.script.pop(0) if server.script else ("text", "spare answer")
                kind, value = step
                if kind == "stall":
                    time.sleep(value)
                    return
                if kind == "interrupt":
                    os.kill(os.getpid(), signal.SIGINT)  # Ctrl-C, pressed while the client waits for this answer
                    time.sleep(value)
                    return
                if kind == "status":
                    self.send_response(value)
                    self.end_headers()
                    self.wfile.write(b"busy")
                    return
                payload = value if kind == "json" else {"choices": [{"message": {"role": "assistant", "content": value}}]}
                data = json.dumps(payload).encode()
                self.send_response(200)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(data)))
                self.end_headers()
                self.wfile.write(data)

            def do_POST(self):
                body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
                server.requests.append((self.path, body, self.headers.get("Authorization")))
                self._answer(body)

            def do_GET(self):
                server.requests.append((self.path, None, self.headers.get("Authorization")))
                if self.path.endswith("/models"):
                    listing = {"object": "list", "data": [{"id": m, "object": "model"} for m in server.models]}
                    server.script.insert(0, ("json", listing))
                self._answer(None)

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.httpd.daemon_threads = True
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}/v1"
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)

    @property
    def chat_requests(self) -> list:
        """The chat-completions requests (a run's check first lists the models)."""
        return [r for r in self.requests if r[0].endswith("/chat/completions")]

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.httpd.shutdown()
        self.httpd.server_close()


def quick_cfg(**kw):
    return PriorsConfig(**{"timeout_s": 0.5, "backoff_s": 0.01, "max_retries": 2, **kw})


def crops(n=2, offset=0):
    rng = np.random.default_rng(1)
    image = (rng.random((40, 60, 3)) * 255).astype(np.uint8)
    mask = np.zeros((40, 60), dtype=bool)
    mask[10:20, 20:35] = True
    cfg = PriorsConfig(crop_size=64)
    out = []
    for i in range(n):
        shifted = np.roll(mask, offset + i * 3, axis=1)
        out.append((f"{i:03d}.jpg", outlined_crop(image, shifted, cfg)))
    return out


def test_select_views_spreads_along_the_trajectory():
    areas = [0, 5, 9, 3, 0, 0, 2, 8, 1, 7, 7, 0]
    assert select_views(areas, 3) == [2, 7, 9]
    assert select_views(areas, 20) == [1, 2, 3, 6, 7, 8, 9, 10]
    assert select_views(areas, 3, min_pixels=6) == [2, 9, 10]  # visible: 2, 7 | 9 | 10
    assert select_views([0, 0], 8) == []


def test_outlined_crop_has_context_and_a_magenta_contour():
    image = np.full((100, 100, 3), 128, dtype=np.uint8)
    mask = np.zeros((100, 100), dtype=bool)
    mask[40:60, 30:70] = True
    crop = np.asarray(outlined_crop(image, mask, PriorsConfig(crop_size=60, crop_context=0.25)))
    assert crop.shape == (30, 60, 3)  # box 40×20 grown by 25% per side → 60×30
    magenta = (crop == [255, 0, 255]).all(axis=-1)
    assert magenta.sum() > 50 and not magenta[15, 30] and (crop[0, 0] == 128).all()


@pytest.mark.parametrize(
    "answer, text",
    [
        ("A red ceramic mug.", "a red ceramic mug"),
        ('"teddy bear"', "teddy bear"),
        ("", None),
        (None, None),
        (["mug"], None),
        ("This is a picture of a small red ceramic coffee mug on a table", None),
        ("I'm sorry, I cannot see", None),
        ("mug. It is red", None),
        ("1234", None),
    ],
)
def test_clean_answer(answer, text):
    assert clean_answer(answer, 6)[0] == text


def test_openai_backend_good_and_malformed_answers_are_cached(tmp_path, monkeypatch):
    monkeypatch.setenv("OPENAI_API_KEY", "sk-test")
    script = [("text", "Coffee mug"), ("text", "   "), ("json", {"choices": []}), ("text", "mug")]
    views = {1: crops(2), 2: crops(2, offset=10)}
    cache = AnswerCache(tmp_path / "cache")
    cfg = quick_cfg(vlm_model="tiny-vl", temperature=0.0)
    with FakeVLM(script) as server:
        describer = OpenAIDescriber(server.url, cfg)
        result = describe_tracks(views, describer, cfg, cache)
        assert len(server.requests) == 4
    path, body, auth = server.requests[0]
    assert path == "/v1/chat/completions" and auth == "Bearer sk-test"
    assert body["model"] == "tiny-vl" and body["temperature"] == 0.0
    image_part = body["messages"][0]["content"][0]
    assert image_part["image_url"]["url"].startswith("data:image/png;base64,")
    assert result.tracks == {1: [{"view": "000.jpg", "text": "coffee mug"}], 2: [{"view": "001.jpg", "text": "mug"}]}
    assert [(r["track"], r["view"], r["rejected"]) for r in result.log] == [
        (1, "001.jpg", "empty"),
        (2, "000.jpg", "not text (dict)"),
    ]
    assert len(list((tmp_path / "cache").glob("*.json"))) == 4  # malformed answers are cached too
    same_crops = describe_tracks({5: crops(2)}, describer, cfg, cache)
    assert same_crops.asked == 0 and same_crops.tracks == {5: [{"view": "000.jpg", "text": "coffee mug"}]}


def test_answers_in_content_parts_are_joined(tmp_path):
    cfg = quick_cfg(vlm_model="m")
    parts = {"choices": [{"message": {"content": [{"type": "text", "text": "potted "}, {"type": "text", "text": "plant"}]}}]}
    with FakeVLM([("json", parts)]) as server:
        assert OpenAIDescriber(server.url, cfg).ask(b"png", "p", 0.0) == "potted plant"


def test_rerun_costs_nothing(tmp_path):
    views = {1: crops(2)}
    cache = AnswerCache(tmp_path / "cache")
    cfg = quick_cfg(vlm_model="m")
    with FakeVLM([("text", "mug"), ("text", "cup")]) as server:
        first = describe_tracks(views, OpenAIDescriber(server.url, cfg), cfg, cache)
        second = describe_tracks(views, OpenAIDescriber(server.url, cfg), cfg, cache)
        assert len(server.requests) == 2
    assert first.tracks == second.tracks and second.asked == 0 and second.cached == 2
    other = quick_cfg(vlm_model="m", prompt="What is it?")
    key_a = cache.key("openai", "m", cfg.prompt, cfg.temperature, b"x")
    assert key_a != cache.key("openai", "m", other.prompt, cfg.temperature, b"x")
    assert key_a != cache.key("openai", "m", cfg.prompt, 0.7, b"x")


def test_5xx_and_timeouts_are_retried_then_succeed(tmp_path):
    cfg = quick_cfg(vlm_model="m")
    with FakeVLM([("status", 503), ("stall", 1.0), ("text", "plant pot")]) as server:
        result = describe_tracks({3: crops(1)}, OpenAIDescriber(server.url, cfg), cfg, AnswerCache(tmp_path))
        assert len(server.requests) == 3
    assert result.tracks == {3: [{"view": "000.jpg", "text": "plant pot"}]}


def test_a_server_that_never_answers_is_an_error_after_the_retries(tmp_path):
    cfg = quick_cfg(vlm_model="m")
    with FakeVLM([("status", 500)] * 3) as server:
        with pytest.raises(SadgsError, match="no answer after 3 attempts") as err:
            describe_tracks({1: crops(1)}, OpenAIDescriber(server.url, cfg), cfg, AnswerCache(tmp_path / "c"))
        assert len(server.requests) == 3
    assert "\n" not in str(err.value)
    assert not list((tmp_path / "c").glob("*.json"))  # nothing cached from a failed request


def test_unreachable_server_and_client_errors(tmp_path):
    cfg = quick_cfg(vlm_model="m", max_retries=1)
    with FakeVLM([]) as server:
        url = server.url
    with pytest.raises(SadgsError, match="no answer after 2 attempts"):
        OpenAIDescriber(url, cfg).ask(b"png", "p", 0.0)
    with FakeVLM([("status", 401)]) as server:
        with pytest.raises(SadgsError, match="HTTP 401"):
            OpenAIDescriber(server.url, cfg).ask(b"png", "p", 0.0)
        assert len(server.requests) == 1  # a client error is not retried


def test_model_name_from_the_environment_or_the_server(monkeypatch):
    cfg = quick_cfg()
    monkeypatch.setenv("SADGS_VLM_MODEL", "env-model")
    assert OpenAIDescriber("http://127.0.0.1:9", cfg).model == "env-model"
    monkeypatch.delenv("SADGS_VLM_MODEL")
    with FakeVLM([], models=["served-model"]) as server:
        assert OpenAIDescriber(server.url, cfg).model == "served-model"
        assert server.requests[0][0] == "/v1/models"


def test_descriptions_from_file_translates_imported_ids(tmp_path):
    path = tmp_path / "d.json"
    write_descriptions(path, {123456: [{"view": "a.jpg", "text": "bird"}]})
    assert descriptions_from_file(path, [1, 2], {123456: 1, 300: 2}) == {1: [{"view": "a.jpg", "text": "bird"}]}
    with pytest.raises(SadgsError, match="do not contain"):
        descriptions_from_file(path, [1, 2], {})
    write_descriptions(path, {1: [{"view": "a.jpg", "text": "bird"}], 9: [{"view": "z.jpg", "text": "lamp"}]})
    with pytest.warns(UserWarning, match="do not appear in the training masks"):
        assert sorted(descriptions_from_file(path, [1, 2], {1: 1, 2: 2})) == [1]
