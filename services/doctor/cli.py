"""`softstewart doctor`: one line per check of the set-up, pass or the fix (see services/doctor/checks.py).

    softstewart doctor [--port /dev/ttyUSB0] [--camera opencv:0] [--skip servos,torch] [--json]
"""

from __future__ import annotations

from typing import Optional

import typer

from services import cliutil
from services.cliutil import BUS_OPTIONS, Options, common_options


def register(app: typer.Typer) -> None:
    @app.command()
    @common_options
    def doctor(
        port: str = typer.Option("", "--port", help="servo bus device (default: the config's actuation.port)"),
        camera: Optional[str] = typer.Option(None, "--camera", help="camera source (default: the config's camera.source)"),
        skip: str = typer.Option("", "--skip", help="checks to leave out, comma-separated: " + ", ".join(
            ["port", "latency", "servos", "router", "camera", "calibration", "tags", "clocks", "torch"])),
        seconds: float = typer.Option(3.0, "--seconds", help="how long to watch the camera"),
        opts: Options = BUS_OPTIONS,
        as_json: bool = typer.Option(False, "--json", help="one JSON object per check, one per line"),
    ):
        """Check the set-up: serial port and permission, latency timer, servos at their IDs and baud, camera,
        calibration, tags and puck, router, clocks, torch and GPU. Exit 1 if anything failed."""
        import json
        from dataclasses import asdict

        from services.doctor.checks import CHECKS, Context, run

        known = {k for k, _ in CHECKS}
        skipped = {s.strip() for s in skip.split(",") if s.strip()}
        if skipped - known:
            cliutil.fail(f"unknown check(s) {', '.join(sorted(skipped - known))}; known: {', '.join(k for k, _ in CHECKS)}")
        cfg = opts.load()
        ctx = Context(
            cfg,
            port or cfg.actuation.port,
            camera or cfg.camera.source,
            base_dir=opts.config.parent if opts.config else None,
            frames_s=seconds,
            servo_timeout_ms=cfg.actuation.status_timeout_ms,
        )

        def show(c) -> None:
            typer.echo(json.dumps(asdict(c)) if as_json else c.line())

        results = run(ctx, skipped, on_result=show)
        failed = [c.name for c in results if c.failed]
        if not as_json:
            typer.echo(f"{len(failed)} check(s) failed: {', '.join(failed)}" if failed else "all checks passed")
        raise typer.Exit(1 if failed else 0)
