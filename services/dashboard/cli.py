"""`softstewart dashboard`: the run live in a browser page, with its controls.

    softstewart dashboard [--port 8765] [--host 127.0.0.1] [--token SECRET] [--fps 15] [--connect EP] [--rig NAME]

Opens its bus session like every other command (services/cliutil.py), so it gets the
same router and access settings. Binds to this machine only unless ``--host`` says
otherwise; anyone who can load the page can pause or stop the run, so give ``--token``
when binding elsewhere.
"""

from __future__ import annotations

import typer

from services import cliutil
from services.cliutil import BUS_OPTIONS, Options, common_options, fail


def register(app: typer.Typer) -> None:
    @app.command()
    @common_options
    def dashboard(
        port: int = typer.Option(8765, help="HTTP port of the page"),
        host: str = typer.Option("127.0.0.1", help="address to bind (0.0.0.0: every interface; give --token)"),
        token: str = typer.Option("", help="if set, the page is http://HOST:PORT/?token=TOKEN and nothing else"),
        fps: float = typer.Option(15.0, help="page updates (snapshot and camera frame) per second"),
        frame_width: int = typer.Option(640, help="camera frames are scaled down to this width for the page"),
        opts: Options = BUS_OPTIONS,
        log_level: str = typer.Option("info", help="debug | info | warning | error"),
    ):
        """Serve a live page of the run: camera with detections, plate, error and reward, health, run controls."""
        import logging
        import threading

        from services.dashboard.service import Dashboard, serve
        from shared.bus import declare_alive

        if not 0 < fps <= 60:
            fail("--fps must be in (0, 60]")
        if not 0 < port < 65536:
            fail("--port must be in 1..65535")
        if frame_width < 16:
            fail("--frame-width must be >= 16")
        cliutil.setup_logging(log_level)
        log = logging.getLogger("softstewart.dashboard")
        cfg = opts.load()
        stop = threading.Event()
        cliutil.stop_on_signals(stop)
        sess = cliutil.session(cfg)
        with sess:
            dash = Dashboard(cfg, sess, frame_width=frame_width)
            token_ = declare_alive(sess, cfg.bus.rig, "dashboard")

            def ready(site):
                q = f"?token={token}" if token else ""
                shown = "127.0.0.1" if host in ("0.0.0.0", "") else host
                log.info("dashboard on http://%s:%d/%s (rig %r)", shown, port, q, cfg.bus.rig)
                if host not in ("127.0.0.1", "localhost", "::1") and not token:
                    log.warning("bound to %s without --token: anyone who reaches the port can stop the run", host)

            try:
                serve(dash, host, port, fps, token, stop, on_ready=ready)
            except OSError as e:
                fail(f"cannot serve on {host}:{port}: {e.strerror or e}")
            finally:
                dash.close()
                token_.undeclare()
        log.info("dashboard stopped")
