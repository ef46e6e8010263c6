"""`sadgs view` speed: query submit → recoloured splats sent, per scene size; page load → first frame. JSON lines.

For each size (default 10k, 100k, 1M Gaussians) a synthetic field (random means, 16-d features and φ; the
real MiniLM encoder, the demo preset's T = 1 and threshold 0.6) is served by the real viewer, and a query is
what the panel's Find button does: encode the text, one folded pass over all Gaussians, recolour, pack the
RGBA words into viser's splat buffer, queue it and flush (`ms_query`, median over the repeats, with its parts
`ms_encode`, `ms_relevancy`, `ms_colour` and `ms_send`; `ms_query_min` is the fastest repeat, the closest to
an idle machine when other jobs share the cores: `load_1min` says how busy it was; `ms_relevancy_1thread`
is the relevancy pass on one thread, which other jobs disturb least). Every repeat asks a new text, so the
text encoder runs each time. Serialising the buffer onto
a browser's websocket happens after that, on viser's event loop: `--run` measures it end to end.

With `--run RUN` (a demo run) and Debian's chromium it also opens the viewer in headless Chromium
(SwiftShader WebGL) and prints the page load to the first drawn frame (`ms_first_frame`), a query typed in the
page to its recoloured pixels (`ms_query_to_pixels`) and the browser's frame time (`ms_per_frame`). Both are
seen through screenshots, which take a frame each, so they are upper bounds by up to one frame plus a
screenshot; `--screenshot F.png` saves the page after the query.

    python benchmarks/viewer.py [--sizes 10000 100000 1000000] [--repeats 5] [--run runs/demo --screenshot docs/viewer_query.png]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import shutil
import statistics
import sys
import tempfile
import time
from io import BytesIO
from pathlib import Path
from typing import Any, Callable, Optional

import numpy as np
import torch

QUERIES = ("red mug", "a plate", "green apple", "the egg", "a pencil", "blue mug", "the book", "an orange",
           "rubik's cube", "green bottle", "a bowl", "the table")
SWIFTSHADER = ("--use-gl=angle", "--use-angle=swiftshader", "--enable-unsafe-swiftshader")
HIDE_TOASTS = ".mantine-Notification-root, .mantine-Notifications-root { display: none !important; }"


def synthetic_session(n: int, root: Path) -> Any:
    """A viewer session on n random Gaussians with a random field and φ, decoded with the real text encoder."""
    from sadgs.config import demo_preset
    from sadgs.gaussians.model import Gaussians
    from sadgs.query.field import SemanticField
    from sadgs.run_folder import RunFolder
    from sadgs.runtime import start_runtime
    from sadgs.scene.types import Camera
    from sadgs.semantic.head import ProjectionHead
    from sadgs.viewer.session import ViewerSession

    g = torch.Generator().manual_seed(n)
    gaussians = Gaussians(
        means=torch.randn(n, 3, generator=g), quats=torch.randn(n, 4, generator=g),
        log_scales=torch.rand(n, 3, generator=g) * 2 - 6, logit_opacities=torch.randn(n, generator=g),
        sh0=torch.randn(n, 1, 3, generator=g) * 0.5, shN=torch.zeros(n, 3, 3), features=torch.randn(n, 16, generator=g),
    )
    cameras = []
    for i, angle in enumerate(np.linspace(0, 2 * math.pi, 8, endpoint=False)):
        eye = np.array([4 * math.cos(angle), 4 * math.sin(angle), 2.0])
        forward = -eye / np.linalg.norm(eye)
        right = np.cross(forward, [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right)
        c2w = np.eye(4)
        c2w[:3, :3] = np.stack([right, np.cross(forward, right), forward], axis=1)
        c2w[:3, 3] = eye
        K = np.array([[200.0, 0, 160], [0, 200.0, 120], [0, 0, 1]])
        cameras.append(Camera(f"view_{i}.png", K, np.linalg.inv(c2w), 320, 240, Path(f"view_{i}.png")))
    cfg = demo_preset()
    runtime = start_runtime(cfg.runtime)
    torch.manual_seed(0)
    head = ProjectionHead(16, 128, 384).eval()
    field = SemanticField(RunFolder(root), gaussians, head, "minilm", cameras, cfg, runtime)
    session = ViewerSession(RunFolder(root), gaussians, cameras, cfg, runtime, field=field)
    session.warm_up()
    return session


def time_queries(app: Any, repeats: int) -> dict[str, float]:
    """Median milliseconds of `repeats` Find presses, each with a text the encoder has not seen."""
    app.submit(QUERIES[-1])  # warm-up: allocations, kernels
    parts: dict[str, list[float]] = {"ms_query": [], "ms_encode": [], "ms_relevancy": [], "ms_colour": [], "ms_send": []}
    for text in QUERIES[:repeats]:
        start = time.perf_counter()
        assert app.submit(text) is not None
        parts["ms_query"].append((time.perf_counter() - start) * 1e3)
        parts["ms_encode"].append(app.session.timings["encode_ms"])
        parts["ms_relevancy"].append(app.session.timings["relevancy_ms"])
        parts["ms_colour"].append(app.timings["colour_ms"])
        parts["ms_send"].append(app.timings["send_ms"])
    figures = {k: round(statistics.median(v), 1) for k, v in parts.items()}
    figures["ms_query_min"] = round(min(parts["ms_query"]), 1)
    figures["ms_relevancy_1thread"] = round(one_thread_relevancy_ms(app.session), 1)
    return figures


def one_thread_relevancy_ms(session: Any, repeats: int = 3) -> float:
    """The per-Gaussian relevancy on one thread (fastest of `repeats`): other jobs on a shared machine slow a
    2-thread OpenMP pass far more than they slow one thread, so this is the figure to compare between runs."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        folded = session.field.folded([QUERIES[0]])
        times = []
        for _ in range(repeats):
            start = time.perf_counter()
            session.field.gaussian_relevancy(folded)
            times.append((time.perf_counter() - start) * 1e3)
        return min(times)
    finally:
        torch.set_num_threads(threads)


def wait_until(condition: Callable[[], Any], timeout: float) -> Any:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = condition()
        if value is not None and value is not False:
            return value
        time.sleep(0.02)
    raise TimeoutError(f"nothing after {timeout:.0f} s")


def browser_figures(run: Path, screenshot: Optional[Path], viewport: tuple[int, int]) -> dict[str, Any]:
    """Page load → first drawn frame, and a query typed in the page → its recoloured pixels, in Chromium."""
    from PIL import Image
    from playwright.sync_api import sync_playwright

    from sadgs.run_folder import RunFolder
    from sadgs.runtime import start_runtime
    from sadgs.viewer.app import start_viewer
    from sadgs.viewer.session import ViewerSession

    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        return {"browser": "skipped: chromium is not installed (apt-get install -y chromium)"}
    cfg = RunFolder(run).load_config()
    session = ViewerSession.open(run, cfg, start_runtime(cfg.runtime))
    with contextlib.redirect_stdout(sys.stderr):
        app = start_viewer(session, "127.0.0.1", 0)
    width, height = viewport

    def shot(page: Any) -> np.ndarray:
        return np.asarray(Image.open(BytesIO(page.screenshot())).convert("RGB")).astype(np.int16)

    try:
        with sync_playwright() as playwright:
            browser = playwright.chromium.launch(executable_path=chromium, headless=True, args=list(SWIFTSHADER))
            page = browser.new_page(viewport={"width": width, "height": height})
            left = (slice(0, height - 90), slice(0, width // 2))  # left of the panel, above the axes gizmo
            start = time.perf_counter()
            page.goto(f"http://127.0.0.1:{app.server.get_port()}/")
            page.add_style_tag(content=HIDE_TOASTS)
            wait_until(lambda: (np.abs(shot(page)[left] - 255).max(axis=-1) > 12).mean() > 0.05, 120)
            first_frame = (time.perf_counter() - start) * 1e3
            time.sleep(2.0)
            before = shot(page)
            box = page.locator("xpath=//label[text()='Query']/ancestor::p/parent::div/following-sibling::div//input")
            box.fill(QUERIES[0])
            start = time.perf_counter()
            page.get_by_role("button", name="Find").click()
            wait_until(lambda: (np.abs(shot(page)[left] - before[left]).max(axis=-1) > 30).mean() > 0.005, 120)
            to_pixels = (time.perf_counter() - start) * 1e3
            frames_per_s = page.evaluate("""() => new Promise(done => { let n = 0; const t0 = performance.now();
                const tick = () => { n++; if (performance.now() - t0 < 3000) requestAnimationFrame(tick);
                else done(n / ((performance.now() - t0) / 1000)); }; requestAnimationFrame(tick); })""")
            if screenshot is not None:
                time.sleep(2.0)
                screenshot.parent.mkdir(parents=True, exist_ok=True)
                Image.open(BytesIO(page.screenshot())).convert("RGB").quantize(colors=192).save(screenshot, optimize=True)
            browser.close()
    finally:
        with contextlib.redirect_stdout(sys.stderr):
            app.stop()
    return {"run": str(run), "load_1min": os.getloadavg()[0], "gaussians": len(session.splats), "viewport": f"{width}x{height}",
            "ms_first_frame": round(first_frame), "ms_query_to_pixels": round(to_pixels),
            "ms_per_frame": round(1000.0 / max(frames_per_s, 1e-3)),
            "webgl": "SwiftShader (software)", "screenshot": str(screenshot) if screenshot else None}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[10_000, 100_000, 1_000_000])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--run", type=Path, default=None, help="a demo run: also time page load and a query in Chromium")
    parser.add_argument("--screenshot", type=Path, default=None, help="with --run: save the page after the query")
    parser.add_argument("--viewport", type=int, nargs=2, default=(1000, 640), metavar=("W", "H"))
    args = parser.parse_args()

    from sadgs.viewer.app import start_viewer

    for n in args.sizes:
        with tempfile.TemporaryDirectory() as tmp:
            session = synthetic_session(n, Path(tmp))
            with contextlib.redirect_stdout(sys.stderr):  # viser prints its address box: keep stdout JSON
                app = start_viewer(session, "127.0.0.1", 0)
            try:
                figures = time_queries(app, args.repeats)
            finally:
                with contextlib.redirect_stdout(sys.stderr):
                    app.stop()
        print(json.dumps({"gaussians": n, **figures, "threads": torch.get_num_threads(), "load_1min": os.getloadavg()[0],
                          "sent": "queued in viser's buffer and flushed, no browser connected"}), flush=True)
    if args.run is not None:
        print(json.dumps(browser_figures(args.run, args.screenshot, tuple(args.viewport))), flush=True)


if __name__ == "__main__":
    main()
