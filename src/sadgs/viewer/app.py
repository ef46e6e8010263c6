"""The viser scene and panel of `sadgs view`, wired to a `ViewerSession`.

Scene: the Gaussians as splats, the training (grey) and held-out (orange) cameras as frustums that move the
browser's camera to theirs when clicked, the up direction and first view from the cameras, a marker at the
best match. Panel: the query box, threshold slider, colouring toggle, match count and best position, the
objects of anchors.json, what a clicked splat is, "export selection", and the 2D view rendered on demand.
GUI state is shared by every browser tab that is open, as in any viser app.
"""

from __future__ import annotations

import errno
import ipaddress
import socket
import time
from typing import Any, Callable, Optional

import numpy as np

from sadgs.errors import SadgsError
from sadgs.viewer.cameras import browser_camera, initial_view, pose, scene_centre, vertical_fov, view_from
from sadgs.viewer.session import PANEL_WIDTH, QueryResult, ViewerSession
from sadgs.viewer.splats import COLOUR_MODES, rgba_words, to_uint8

SPLATS = "/gaussians"
IDLE_STATUS = "Type a query and press **Find**, or click an object below."
TRAIN_COLOUR = (90, 90, 90)
TEST_COLOUR = (230, 120, 20)


def is_loopback(host: str) -> bool:
    """Whether a bind address only accepts connections from this machine."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def check_port(host: str, port: int) -> None:
    """A one-line error when `host:port` cannot be bound (viser would silently move to the next port)."""
    if not 0 <= port <= 65535:
        raise SadgsError(f"--port {port}: not a TCP port (use 1024–65535, e.g. --port 8080)")
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except socket.gaierror as exc:
        raise SadgsError(f"--host {host}: not an address of this machine ({exc.strerror}; use 127.0.0.1)") from None
    family, _, _, _, address = infos[0]
    with socket.socket(family, socket.SOCK_STREAM) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as the server binds: TIME_WAIT is free
        try:
            probe.bind(address)
        except OSError as exc:
            if exc.errno == errno.EADDRINUSE:
                raise SadgsError(f"--port {port}: {host}:{port} is already in use (stop the program using it, "
                                 f"or pass another --port, e.g. --port {port + 1})") from None
            raise SadgsError(f"--host {host} --port {port}: cannot listen there ({exc.strerror}; "
                             "use --host 127.0.0.1 and a port above 1023)") from None


class ViewerApp:
    """A running viewer: the viser server, its scene and panel, and the session they show."""

    def __init__(self, server: Any, session: ViewerSession) -> None:
        self.server = server
        self.session = session
        self.timings: dict[str, float] = {}
        """Milliseconds of the last query's steps: decode, colour, send (queued for the browser), total."""
        self._build_scene()
        self._build_panel()

    # ---- scene ----------------------------------------------------------------------------------
    def _build_scene(self) -> None:
        session, scene = self.session, self.server.scene
        splats = session.splats
        self.splats = scene.add_gaussian_splats(
            SPLATS, centers=splats.centers, covariances=splats.covariances, rgbs=to_uint8(splats.rgbs),
            opacities=to_uint8(splats.opacities),
        )
        view = initial_view(session.cameras, splats.centers, session.visible)
        self.centre = scene_centre(splats.centers, session.visible)
        positions = np.stack([c.center for c in session.cameras]) if session.cameras else self.centre[None]
        self.extent = max(float(np.linalg.norm(positions - self.centre, axis=1).max()), 1e-3)
        self.up = view.up
        scene.set_up_direction(tuple(float(v) for v in view.up))
        self.server.initial_camera.up = view.up
        self.server.initial_camera.position = view.position
        self.server.initial_camera.look_at = view.look_at
        self.server.initial_camera.fov = view.fov
        self.server.initial_camera.near = 0.01 * self.extent
        self.server.initial_camera.far = 100.0 * self.extent
        self.frustums = []
        for camera in session.cameras:
            wxyz, position = pose(camera)
            handle = scene.add_camera_frustum(
                f"/cameras/{camera.name.replace('/', '_')}", fov=vertical_fov(camera), aspect=camera.width / camera.height,
                scale=0.03 * self.extent, thickness=1.5, thickness_units="screen", wxyz=wxyz, position=position,
                color=TEST_COLOUR if camera.split == "test" else TRAIN_COLOUR, cast_shadow=False, receive_shadow=False,
            )
            handle.on_click(self._jump_handler(camera))
            self.frustums.append(handle)
        marker = 0.012 * self.extent
        self.best_marker = scene.add_icosphere("/best_match", radius=marker, color=(255, 230, 0), visible=False,
                                               cast_shadow=False, receive_shadow=False)
        self.pick_marker = scene.add_icosphere("/clicked", radius=0.7 * marker, color=(0, 200, 255), visible=False,
                                               cast_shadow=False, receive_shadow=False)
        scene.on_click()(self._on_scene_click)

    def _jump_handler(self, camera: Any) -> Callable[[Any], None]:
        def jump(event: Any) -> None:
            view = view_from(camera, self.centre, self.up)
            with event.client.atomic():
                event.client.camera.position = view.position
                event.client.camera.look_at = view.look_at
                event.client.camera.fov = view.fov
            self.clicked.content = f"moved to camera **{camera.name}** ({camera.split})"
        return jump

    # ---- panel ----------------------------------------------------------------------------------
    def _build_panel(self) -> None:
        gui, session = self.server.gui, self.session
        off = not session.semantic
        if session.banner:
            self.banner = gui.add_markdown(f"**⚠ {session.banner}**")
        with gui.add_folder("Query"):
            self.text = gui.add_text("Query", initial_value="", disabled=off,
                                     hint="a short phrase such as 'red mug'; press Find")
            self.find = gui.add_button("Find", disabled=off)
            self.threshold = gui.add_slider("Threshold", min=0.0, max=1.0, step=0.01,
                                            initial_value=round(session.threshold, 2), disabled=off,
                                            hint="a Gaussian matches when its relevancy exceeds this")
            self.mode = gui.add_dropdown("Colour", options=COLOUR_MODES, initial_value=session.mode, disabled=off,
                                         hint="matches: highlight the matches, fade the rest; relevancy: colour map")
            self.clear_button = gui.add_button("Clear", disabled=off)
            self.status = gui.add_markdown(IDLE_STATUS if session.semantic else "Queries need a semantic stage.")
            self.export = gui.add_button("Export selection", disabled=off,
                                         hint=f"writes the object (what `sadgs export` selects at this threshold) as a 3DGS PLY into "
                                              f"{session.run.root / 'exports'}")
        self.object_buttons = []
        if session.objects:
            with gui.add_folder("Objects (priors/anchors.json)"):
                for index, obj in enumerate(session.objects):
                    button = gui.add_button(obj.name, hint="kept: " + "; ".join(obj.kept) if obj.kept else None)
                    button.on_click(self._object_handler(index))
                    self.object_buttons.append(button)
        self.show_cameras = gui.add_checkbox("Show cameras", initial_value=True,
                                             hint="training cameras grey, held-out orange; click one to look through it")
        self.show_cameras.on_update(lambda event: self._show_cameras(self.show_cameras.value))
        with gui.add_folder("Clicked"):
            self.clicked = gui.add_markdown("Click a splat to see what it is, or a camera to look through it.")
        with gui.add_folder("2D view"):
            self.render_button = gui.add_button("Render this view",
                                                hint=f"renders the current view on the server ({session.runtime.backend} backend)")
            self.view_image = gui.add_image(np.full((8, 8, 3), 255, np.uint8), format="png", visible=False)
            self.view_caption = gui.add_markdown("")
        self.find.on_click(lambda event: self.submit(self.text.value))
        self.threshold.on_update(lambda event: self._guard(lambda: self._threshold_changed(self.threshold.value)))
        self.mode.on_update(lambda event: self._guard(lambda: self._mode_changed(self.mode.value)))
        self.clear_button.on_click(lambda event: self._guard(self._clear))
        self.export.on_click(lambda event: self._guard(self._export))
        self.render_button.on_click(lambda event: self._guard(lambda: self._render(event.client)))

    def _guard(self, action: Callable[[], None]) -> None:
        """Run a panel action; a user error goes to the status line, never to a traceback."""
        try:
            action()
        except SadgsError as exc:
            self.status.content = f"**refused**: {exc}"

    # ---- actions --------------------------------------------------------------------------------
    def submit(self, text: str) -> Optional[QueryResult]:
        """Answer a query from the panel: decode, recolour, send; a bad text is refused in the status line."""
        start = time.perf_counter()
        try:
            result = self.session.query(text)
        except SadgsError as exc:
            self.status.content = f"**refused**: {exc}"
            return None
        decoded = time.perf_counter()
        self._show(result)
        self.timings["decode_ms"] = (decoded - start) * 1e3
        self.timings["total_ms"] = (time.perf_counter() - start) * 1e3
        return result

    def _object_handler(self, index: int) -> Callable[[Any], None]:
        def highlight(event: Any) -> None:
            def run() -> None:
                result = self.session.highlight_object(index)
                self._show(result)
                kept = "; ".join(self.session.objects[index].kept)
                self.status.content += f"  \nanchor of track {self.session.objects[index].track_id}, kept: {kept}"
            self._guard(run)
        return highlight

    def _threshold_changed(self, value: float) -> None:
        result = self.session.set_threshold(float(value))
        if result is not None:
            self._show(result)

    def _mode_changed(self, mode: str) -> None:
        self.session.set_mode(mode)
        result = self.session.result()
        if result is not None:
            self._show(result)

    def _clear(self) -> None:
        self.session.clear()
        self._send_colours()
        self.best_marker.visible = False
        self.status.content = IDLE_STATUS

    def _show(self, result: QueryResult) -> None:
        """Send the current colours, move the best-match marker, update the status line."""
        self._send_colours()
        self.best_marker.position = result.best_position
        self.best_marker.visible = True
        self.status.content = result.markdown()

    def _send_colours(self) -> None:
        start = time.perf_counter()
        rgbs, opacities = self.session.colours()
        buffer = self.splats.buffer.copy()
        buffer[:, 7] = rgba_words(rgbs, opacities)
        coloured = time.perf_counter()
        self.splats.buffer = buffer
        self.server.flush()
        self.timings["colour_ms"] = (coloured - start) * 1e3
        self.timings["send_ms"] = (time.perf_counter() - coloured) * 1e3

    def _show_cameras(self, visible: bool) -> None:
        for frustum in self.frustums:
            frustum.visible = visible

    def _export(self) -> None:
        path, count = self.session.export_selection()
        self.status.content += f"  \nexported {count} Gaussians to `{path}`"

    def _on_scene_click(self, event: Any) -> None:
        index, text = self.session.describe_pick(event.ray_origin, event.ray_direction)
        self.clicked.content = text
        if index is not None:
            self.pick_marker.position = tuple(float(v) for v in self.session.splats.centers[index])
        self.pick_marker.visible = index is not None

    def _render(self, client: Any) -> None:
        cam = client.camera
        camera = browser_camera(cam.wxyz, cam.position, cam.fov, cam.aspect, PANEL_WIDTH)
        image, caption = self.session.render_view(camera)
        self.view_image.image = image
        self.view_image.visible = True
        self.view_caption.content = caption

    def stop(self) -> None:
        self.server.stop()


def start_viewer(session: ViewerSession, host: str = "127.0.0.1", port: int = 8080) -> ViewerApp:
    """Serve a session on host:port (port 0: any free port); a port in use is a one-line error."""
    import viser

    check_port(host, port)
    server = viser.ViserServer(host=host, port=port, label=f"sadgs · {session.run.root.name}", verbose=False)
    if port and server.get_port() != port:  # taken between the check and the bind: viser moved on
        server.stop()
        raise SadgsError(f"--port {port}: {host}:{port} is already in use (pass another --port, e.g. --port {port + 1})")
    try:
        return ViewerApp(server, session)
    except BaseException:
        server.stop()
        raise


def url(host: str, port: int) -> str:
    """The address to open in a browser (IPv6 hosts in brackets; the wildcard shown as localhost)."""
    shown = "localhost" if host in ("0.0.0.0", "::", "") else host
    return f"http://[{shown}]:{port}/" if ":" in shown else f"http://{shown}:{port}/"
