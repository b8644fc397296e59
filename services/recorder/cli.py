"""`softstewart record` and `softstewart replay`: bus topics to an MCAP file and back.

    softstewart record [TOPICS...] -o FILE.mcap [--seconds S] [--frames raw|png|jpeg] [--frame-hz N]
                                                                          (no topics: every topic)
    softstewart replay FILE.mcap [TOPICS...] [--speed 1] [--keep-stamps]

An existing FILE is never overwritten: the recording goes to the next free FILE-N.mcap.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

from services import cliutil
from services.cliutil import BUS_OPTIONS, Options, common_options, fail


def free_path(path: Path) -> Path:
    """``path``, or ``stem-N.suffix`` with the first N that names no file yet."""
    if not path.exists():
        return path
    n = 1
    while (p := path.with_name(f"{path.stem}-{n}{path.suffix}")).exists():
        n += 1
    return p


def register(app: typer.Typer) -> None:
    @app.command()
    @common_options
    def record(
        topics: Optional[list[str]] = typer.Argument(None, help="topic names (default: every topic)"),
        output: Path = typer.Option(..., "-o", "--output", help="the MCAP file to write"),
        seconds: float = typer.Option(0.0, help="stop after this many seconds (0: until SIGINT/SIGTERM)"),
        frames: str = typer.Option("raw", help="camera frames as raw (foxglove.RawImage, zstd chunks; lossless, "
                                               "cheap, ~0.9 MB each) | png (foxglove.CompressedImage; lossless, "
                                               "half the bytes, costly at 60 Hz) | jpeg (foxglove.CompressedImage; "
                                               "lossy, a tenth of the bytes)"),
        frame_hz: float = typer.Option(0.0, "--frame-hz", help="keep at most this many camera frames a second "
                                                               "(0: every frame; the sim renders 60)"),
        opts: Options = BUS_OPTIONS,
        log_level: str = typer.Option("info", help="debug | info | warning | error"),
    ):
        """Record bus topics into an MCAP file (JSON with schemas; camera frames as lossless Foxglove images)."""
        import logging
        import threading
        import time

        from services.recorder.service import Recorder
        from shared.topics import TOPICS

        cliutil.setup_logging(log_level)
        log = logging.getLogger("softstewart.recorder")
        names = list(topics or TOPICS)
        unknown = [n for n in names if n not in TOPICS]
        if unknown:
            fail(f"unknown topic(s) {', '.join(unknown)}; known: {', '.join(sorted(TOPICS))}")
        if seconds < 0:
            fail("--seconds must be >= 0")
        if frames not in ("raw", "png", "jpeg"):
            fail(f"--frames must be raw, png or jpeg, got {frames!r}")
        if frame_hz < 0:
            fail("--frame-hz must be >= 0 (0: every frame)")
        if not output.parent.is_dir():
            fail(f"no directory {output.parent} for {output.name}")
        path = free_path(output)
        cfg = opts.load()
        stop = threading.Event()
        cliutil.stop_on_signals(stop)
        sess = cliutil.session(cfg)
        with sess:
            rec = Recorder(sess, cfg.bus.rig, names, path, frame_format=frames, frame_hz=frame_hz)
            log.info("recording %d topics of rig %r into %s (frames: %s%s)", len(names), cfg.bus.rig, path, frames,
                     f" at {frame_hz:g} Hz" if frame_hz else "")
            t0 = time.monotonic()
            while not stop.wait(0.2):
                if seconds and time.monotonic() - t0 >= seconds:
                    break
            counts = rec.close()
        dropped = {k: v for k, v in rec.dropped.items() if v}
        lost = {k: v for k, v in rec.lost.items() if v}
        size_mb = path.stat().st_size / 1e6
        minutes = max(time.monotonic() - t0, 1e-3) / 60
        log.info("recorded %s into %s (%.1f MB, %.1f MB/min%s)%s%s", json.dumps(counts), path, size_mb,
                 size_mb / minutes, f", {rec.thinned} frames left out for --frame-hz" if rec.thinned else "",
                 f"; dropped {json.dumps(dropped)} ({rec.last_error})" if dropped else "",
                 f"; lost on the way (seq gaps, the bus was congested) {json.dumps(lost)}" if lost else "")

    @app.command()
    @common_options
    def replay(
        path: Path = typer.Argument(..., help="an MCAP file written by `softstewart record`"),
        topics: Optional[list[str]] = typer.Argument(None, help="only these topics (default: all recorded)"),
        speed: float = typer.Option(1.0, help="pace: 1 as recorded, 2 twice as fast"),
        keep_stamps: bool = typer.Option(False, help="publish the recorded stamps (default: moved to now)"),
        identity: str = typer.Option("cli", help="the lab profile identity to publish as (frames are the sim's)"),
        opts: Options = BUS_OPTIONS,
        log_level: str = typer.Option("info", help="debug | info | warning | error"),
    ):
        """Put a recording back on the bus at its own pace (e.g. frames, for perception or a new learner)."""
        import logging
        import threading

        from services.recorder.service import replay as run_replay
        from shared.topics import TOPICS

        cliutil.setup_logging(log_level)
        log = logging.getLogger("softstewart.recorder")
        if not path.is_file():
            fail(f"no recording {path}")
        if speed <= 0:
            fail("--speed must be > 0")
        unknown = [n for n in (topics or []) if n not in TOPICS]
        if unknown:
            fail(f"unknown topic(s) {', '.join(unknown)}; known: {', '.join(sorted(TOPICS))}")
        cfg = opts.load()
        stop = threading.Event()
        cliutil.stop_on_signals(stop)
        sess = cliutil.session(cfg, identity=identity)
        with sess:
            try:
                counts = run_replay(sess, cfg.bus.rig, path, list(topics) if topics else None, speed,
                                    shift=not keep_stamps, stop=stop,
                                    on_start=lambda off: log.info("replaying %s, stamps shifted by %d ns",
                                                                  path, off))
            except Exception as e:  # a damaged or foreign file
                fail(f"cannot replay {path}: {e}")
        log.info("replayed %s", json.dumps(counts))
