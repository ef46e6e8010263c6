"""`sadgs view` in a real headless Chromium (Debian's, driven by Playwright; no Playwright browser download).

The viewer serves the demo run; the page loads viser's client, draws the splats with WebGL (SwiftShader on a
machine without a GPU), and a query typed into the panel recolours the matching Gaussians: on the server
(their colours change, the others' do not), in the panel (the match count) and on screen (the pixels inside
the matches' projected box change). Locally the test skips when Chromium is absent; in CI (CI=true) it fails.
"""

from __future__ import annotations

import os
import shutil
import time
from typing import Any, Callable

import numpy as np
import pytest

from sadgs.gaussians.ply import load_ply
from sadgs.pipeline.demo import DEMO_QUERIES
from sadgs.viewer.app import start_viewer
from sadgs.viewer.cameras import browser_camera, project
from sadgs.viewer.splats import to_uint8

pytestmark = pytest.mark.slow  # end-to-end runs: left out of the fast tier (-m "not slow")

QUERY = DEMO_QUERIES[0]
SWIFTSHADER = ("--use-gl=angle", "--use-angle=swiftshader", "--enable-unsafe-swiftshader")
"""Software WebGL: headless Chromium on a machine without a GPU draws through SwiftShader."""
VIEWPORT = {"width": 800, "height": 560}
HIDE_TOASTS = ".mantine-Notification-root, .mantine-Notifications-root { display: none !important; }"
"""viser warns in a toast that WebGL runs in software; it would cover part of the scene in screenshots."""
IN_CI = os.environ.get("CI") == "true"


def chromium_path() -> str:
    """Debian's chromium; skipped locally when absent, a failure in CI (where .ci/run installs it)."""
    path = shutil.which("chromium") or shutil.which("chromium-browser")
    if path:
        return path
    if IN_CI:
        pytest.fail("chromium is not installed: .ci/run installs it with `apt-get install -y chromium`")
    pytest.skip("chromium is not installed (apt-get install -y chromium)")


@pytest.fixture(scope="module")
def browser():
    path = chromium_path()
    if IN_CI:
        from playwright.sync_api import sync_playwright
    else:
        sync_playwright = pytest.importorskip("playwright.sync_api").sync_playwright
    with sync_playwright() as playwright:
        chromium = playwright.chromium.launch(executable_path=path, headless=True, args=list(SWIFTSHADER))
        yield chromium
        chromium.close()


@pytest.fixture
def viewer(session):
    app = start_viewer(session, "127.0.0.1", 0)
    yield app
    app.stop()


def wait_until(condition: Callable[[], Any], timeout: float, what: str) -> Any:
    deadline = time.monotonic() + timeout
    while True:
        value = condition()
        if value is not None and value is not False:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")
        time.sleep(0.1)


def field_input(page: Any, label: str, kind: str = "") -> Any:
    """The input of a viser panel field by its label (viser's labels are not tied to their inputs)."""
    return page.locator(f"xpath=//label[text()='{label}']/ancestor::p/parent::div/following-sibling::div//input{kind}")


def screenshot(page: Any) -> np.ndarray:
    from io import BytesIO

    from PIL import Image

    return np.asarray(Image.open(BytesIO(page.screenshot())).convert("RGB")).astype(np.int16)


def scene_mask(page: Any) -> np.ndarray:
    """Pixels of the 3D canvas not covered by the panel or the axes gizmo (bottom left)."""
    height, width = VIEWPORT["height"], VIEWPORT["width"]
    mask = np.ones((height, width), bool)
    panel = page.locator('[data-testid="floating-panel-resize-right"]').locator("xpath=..").bounding_box()
    x0, y0 = int(panel["x"]) - 2, int(panel["y"]) - 2
    mask[max(y0, 0): int(y0 + panel["height"]) + 4, max(x0, 0): int(x0 + panel["width"]) + 4] = False
    mask[height - 90:, :90] = False
    return mask


def drawn_fraction(image: np.ndarray, mask: np.ndarray) -> float:
    """Share of the scene's pixels that are not the empty background (white)."""
    return float(((np.abs(image - 255).max(axis=-1) > 12) & mask).sum() / mask.sum())


def test_a_query_typed_in_chromium_lights_up_the_matching_splats(browser, viewer, demo_run, tmp_path):
    session = viewer.session
    page = browser.new_page(viewport=VIEWPORT)
    page.goto(f"http://127.0.0.1:{viewer.server.get_port()}/")
    page.add_style_tag(content=HIDE_TOASTS)
    page.get_by_role("button", name="Find").wait_for(timeout=60_000)
    client = wait_until(lambda: next(iter(viewer.server.get_clients().values()), None), 60, "the page to connect")
    mask = scene_mask(page)
    # the splats are drawn (WebGL through SwiftShader), and the frame has settled
    wait_until(lambda: drawn_fraction(screenshot(page), mask) > 0.02, 60, "the splats to be drawn")
    before = wait_until(lambda: (lambda a, b: b if np.abs(a - b).max() <= 2 else None)(screenshot(page), screenshot(page)),
                        60, "a still frame")
    base = to_uint8(session.splats.rgbs)
    np.testing.assert_array_equal(viewer.splats.rgbs, base)

    # an empty query and a paragraph are refused in the panel
    query_box = field_input(page, "Query")
    page.get_by_role("button", name="Find").click()
    page.get_by_text("refused: empty query").wait_for(timeout=60_000)
    query_box.fill("a" * 250)
    page.get_by_role("button", name="Find").click()
    page.get_by_text("at most 200").wait_for(timeout=60_000)
    assert session.relevancy is None

    query_box.fill(QUERY)
    page.get_by_role("button", name="Find").click()
    page.get_by_text(f"Gaussians above {session.cfg.query.relevancy_threshold:.2f}").wait_for(timeout=60_000)
    # the toy run is barely trained, so pick a threshold that selects its most relevant tenth with the slider
    visible_rel = session.relevancy[session.visible]
    threshold = float(np.floor(np.quantile(visible_rel, 0.9) * 100) / 100)
    number = field_input(page, "Threshold", "[@inputmode='decimal']")
    number.fill(f"{threshold:.2f}")
    number.press("Enter")
    selected = wait_until(lambda: session.selected() if session.threshold == pytest.approx(threshold) else None, 60,
                          "the slider to reach the server")
    count, total = int(selected.sum()), len(selected)
    assert 0 < count < total
    page.get_by_text(f"{count} of {total} Gaussians above {threshold:.2f}").wait_for(timeout=60_000)

    # server state: the matches changed colour, nothing else did
    served = wait_until(lambda: (lambda c: c if np.any(c != base) else None)(viewer.splats.rgbs.copy()), 60,
                        "recoloured splats")
    assert np.all(np.any(served[selected] != base[selected], axis=1))
    np.testing.assert_array_equal(served[~selected], base[~selected])

    # on screen: the pixels inside the matches' projected box changed
    camera = client.camera
    view = browser_camera(camera.wxyz, camera.position, camera.fov, camera.aspect, VIEWPORT["width"])
    xy, depth = project(view, session.splats.centers[selected])
    xy = xy[depth > 0]
    assert len(xy), "no match in front of the camera"
    x0, y0 = np.clip(np.floor(xy.min(axis=0)).astype(int) - 3, 0, None)
    x1, y1 = np.ceil(xy.max(axis=0)).astype(int) + 4
    box = np.zeros_like(mask)
    box[y0:y1, x0:x1] = True
    box &= mask
    assert box.sum() > 50, f"the matches' box {x0, y0, x1, y1} is hidden behind the panel"
    after = wait_until(lambda: (lambda a: a if (np.abs(a - before).max(axis=-1) > 30)[box].mean() > 0.05 else None)(
        screenshot(page)), 60, "the recoloured splats on screen")
    changed = (np.abs(after - before).max(axis=-1) > 30)
    assert changed[box].mean() > 0.05
    from PIL import Image

    Image.fromarray(before.astype(np.uint8)).save(tmp_path / "before.png")
    Image.fromarray(after.astype(np.uint8)).save(tmp_path / "after.png")

    # export: the server writes the selection into RUN/exports under its own name
    page.get_by_role("button", name="Export selection").click()
    page.get_by_text("exported").wait_for(timeout=60_000)
    exported = demo_run / "exports" / f"red_mug_{threshold:.2f}.ply"
    page.get_by_text(f"exported {len(load_ply(exported))} Gaussians").wait_for(timeout=60_000)

    # an object of anchors.json highlights its anchor
    first = session.objects[0].name
    page.get_by_role("button", name=first, exact=True).first.click()
    wait_until(lambda: session.label == first, 60, "the object's highlight")

    # clicking a camera frustum moves the browser's camera there
    target = session.cameras[3]
    viewer._jump_handler(target)(type("Click", (), {"client": client})())
    wait_until(lambda: np.allclose(client.camera.position, target.center, atol=1e-3), 60, "the camera jump")

    # the 2D panel renders the current view on the server
    page.get_by_role("button", name="Render this view").click()
    page.get_by_text("relevancy to").wait_for(timeout=60_000)
    assert viewer.view_image.visible and viewer.view_image.image.shape[1] > 320
    page.close()
