"""`sadgs view RUN [--host 127.0.0.1] [--port 8080]`: open a run in the browser and query it by text.

Starts from the run's recorded config (its decoding temperature, canonical phrases, relevancy threshold,
runtime); a flag given here overrides it, like every command on a run.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated

import tyro

from sadgs.config import DecodingConfig, QueryConfig, RuntimeConfig


@dataclass
class ViewCommand:
    """Open a run in the browser (viser): the Gaussians as splats, the cameras, a text query box that lights up
    the matching Gaussians, the scene's objects, export of the selection, a server-rendered 2D view."""

    run_dir: Annotated[Path, tyro.conf.Positional, tyro.conf.arg(metavar="RUN")]
    """Run folder with a complete geometry stage (with a semantic stage it can be queried)."""
    host: str = "127.0.0.1"
    """Address to listen on; anything but this machine's loopback lets other machines open the viewer."""
    port: int = 8080
    """TCP port to listen on (0: any free port)."""
    runtime: RuntimeConfig = field(default_factory=RuntimeConfig)
    decoding: DecodingConfig = field(default_factory=DecodingConfig)
    query: QueryConfig = field(default_factory=QueryConfig)

    def run(self) -> int:
        import importlib.util

        from sadgs.config import with_sections
        from sadgs.errors import SadgsError
        from sadgs.run_folder import RunFolder
        from sadgs.runtime import start_runtime

        if importlib.util.find_spec("viser") is None:
            raise SadgsError("sadgs view needs viser (pip install 'sadgs[viewer]')")
        from sadgs.viewer.app import check_port, is_loopback, start_viewer, url
        from sadgs.viewer.session import ViewerSession

        cfg = with_sections(RunFolder(self.run_dir).load_config(), self)
        if not is_loopback(self.host):
            warnings.warn(f"--host {self.host}: the viewer has no login, so anyone who can reach this machine can "
                          "open it and write into RUN/exports (the default 127.0.0.1 keeps it local)")
        check_port(self.host, self.port)  # before loading, so a taken port fails in a second
        session = ViewerSession.open(self.run_dir, cfg, start_runtime(cfg.runtime))
        app = start_viewer(session, self.host, self.port)
        if session.banner:
            print(f"sadgs view: {session.banner}", flush=True)
        print(f"sadgs view: {len(session.splats)} Gaussians, {len(session.cameras)} cameras, "
              f"{len(session.objects)} objects; open {url(self.host, app.server.get_port())} (Ctrl-C stops)", flush=True)
        try:
            while True:
                time.sleep(3600)
        finally:
            app.stop()
