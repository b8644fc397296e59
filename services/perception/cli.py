"""`softstewart perception`: the camera-side service (tags, puck, state at the frame rate).

    softstewart perception [--preset NAME] [--config FILE] [--set K=V] [--connect EP] [--rig NAME]
                           [--source zenoh|opencv:INDEX|opencv:PATH] [--seconds S]

A bad config, calibration file or camera is one line on stderr and exit code 2.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from services import cliutil
from services.cliutil import BUS_OPTIONS, Options, common_options
from services.cliutil import fail as _fail


def register(app: typer.Typer) -> None:
    @app.command()
    @common_options
    def perception(
        opts: Options = BUS_OPTIONS,
        source: Optional[str] = typer.Option(
            None, help="zenoh | opencv:INDEX | opencv:PATH (default: camera.source)"
        ),
        seconds: float = typer.Option(0.0, help="stop after this many seconds (0: until SIGINT/SIGTERM)"),
        report_s: float = typer.Option(
            5.0, "--report-s", help="print rate, timing and drop counts this often"
        ),
        snapshot_dir: Optional[Path] = typer.Option(
            None, "--snapshot-dir", help="write annotated frames here (the newest 20 are kept)"
        ),
        snapshot_every: int = typer.Option(
            60, "--snapshot-every", help="with --snapshot-dir: every N-th frame"
        ),
        publish_frames: int = typer.Option(
            0, "--publish-frames", help="put every N-th camera frame on `frame` (dashboard, recordings; "
            "0: never; not with --source zenoh, whose frames are there already)"
        ),
    ):
        """Estimate puck and plate state from camera frames and publish it on `state`."""
        import threading

        import cv2

        from services.cliutil import setup_logging
        from services.perception.calibration import intrinsics
        from services.perception.camera import CameraError, open_camera, parse_source
        from services.perception.service import PerceptionService
        from services.router.cli import wait_for_signal
        from shared.bus import BusError, open_session
        from shared.topics import topic

        setup_logging("info")
        cv2.setNumThreads(1)  # one core: OpenCV's pool only adds contention next to the detector
        cfg = opts.load()
        rig_name = cfg.bus.rig
        src = source or cfg.camera.source
        camera = None
        try:
            topic("state").key(rig_name)
            kind, _ = parse_source(src)
            intr = intrinsics(cfg.camera, base_dir=opts.config.parent if opts.config else None)
            if publish_frames < 0:
                raise ValueError("--publish-frames must be >= 0")
            if publish_frames and kind == "zenoh":
                raise ValueError("--publish-frames is for a camera of perception's own: with --source zenoh "
                                 "the frames are on the bus already")
            if kind == "opencv":  # a missing device is reported before (and without) the bus
                camera = open_camera(src, cfg.camera)
        except (ValueError, CameraError) as e:  # CalibrationError is a ValueError
            _fail(str(e))
        stop = threading.Event()
        wait_for_signal(stop)
        try:
            session = open_session(
                connect=cfg.bus.connect, zenoh_config=cfg.bus.zenoh_config or None, identity="perception"
            )
        except BusError as e:
            if camera is not None:
                camera.close()
            _fail(str(e))
        with session:
            if camera is None:
                camera = open_camera(src, cfg.camera, session=session, rig=rig_name)
            svc = PerceptionService(
                cfg,
                camera,
                intr,
                session,
                rig_name,
                snapshot_dir=snapshot_dir,
                snapshot_every=max(snapshot_every, 0),
                publish_frames=publish_frames,
            )
            typer.echo(
                f"perception: source {src}, intrinsics from {intr.source}, publishing {topic('state').key(rig_name)}",
                err=True,
            )
            try:
                svc.run(stop, seconds=seconds, report_every_s=report_s)
            except CameraError as e:
                if not str(e).endswith("end of the video file"):
                    _fail(str(e))
                typer.echo(f"perception: {e}", err=True)
            finally:
                svc.close()
        typer.echo("perception stopped", err=True)

    cal_app = typer.Typer(
        help="Make the calibrations perception loads: camera intrinsics (ChArUco), the plate's tag offsets.",
        no_args_is_help=True,
    )
    app.add_typer(cal_app, name="calibrate")

    @cal_app.command("board")
    def calibrate_board(
        out: Path = typer.Argument(..., help="PNG to print (at 100 % scale; then measure the squares)"),
        squares: str = typer.Option("7x5", help="board squares across x down"),
        square_mm: float = typer.Option(30.0, "--square-mm", help="square edge, mm"),
        marker_mm: float = typer.Option(22.0, "--marker-mm", help="marker edge, mm"),
        dictionary: str = typer.Option("DICT_5X5_100", help="ArUco dictionary"),
        dpi: int = typer.Option(300, help="printer resolution"),
    ):
        """Write the ChArUco board image that `calibrate camera` expects (same options)."""
        import cv2

        from services.perception.calibrate import BoardSpec, CalibrateError

        try:
            sx, sy = (int(v) for v in squares.lower().split("x"))
            spec = BoardSpec(sx, sy, square_mm / 1000.0, marker_mm / 1000.0, dictionary)
            px_per_mm = dpi / 25.4
            size = (round(sx * square_mm * px_per_mm), round(sy * square_mm * px_per_mm))
            img = spec.make().generateImage(size, marginSize=round(10 * px_per_mm), borderBits=1)
        except ValueError as e:  # a bad --squares, or a CalibrateError
            _fail(str(e) if isinstance(e, CalibrateError) else f"--squares is COLSxROWS, e.g. 7x5, got {squares!r}")
        if not cv2.imwrite(str(out), img):
            _fail(f"cannot write {out}")
        typer.echo(f"{out}: {sx}x{sy} squares of {square_mm} mm, markers {marker_mm} mm, {dictionary}, {dpi} dpi")

    @cal_app.command("camera")
    @common_options
    def calibrate_camera(
        images: Optional[Path] = typer.Option(None, "--images", help="a folder of board images (png/jpg) instead of live"),
        source: Optional[str] = typer.Option(None, help="live camera: opencv:INDEX | zenoh (default: camera.source)"),
        frames: int = typer.Option(25, help="live: views to collect"),
        every_s: float = typer.Option(0.7, "--every-s", help="live: least time between kept views (move the board)"),
        timeout_s: float = typer.Option(180.0, "--timeout-s", help="live: give up after this long"),
        squares: str = typer.Option("7x5", help="board squares across x down"),
        square_mm: float = typer.Option(30.0, "--square-mm", help="printed square edge, mm (measure it)"),
        marker_mm: float = typer.Option(22.0, "--marker-mm", help="printed marker edge, mm"),
        dictionary: str = typer.Option("DICT_5X5_100", help="ArUco dictionary of the board"),
        out: Path = typer.Option(Path("camera_calibration.yaml"), "--out", help="calibration file to write"),
        write_config: Optional[Path] = typer.Option(
            None, "--write-config", help="also set camera.calibration_file (and the resolution) in this TOML config"
        ),
        opts: Options = BUS_OPTIONS,
        as_json: bool = typer.Option(False, "--json", help="print the result as one JSON object"),
    ):
        """Calibrate the camera from a ChArUco board: prints the reprojection error, writes the intrinsics file."""
        import json

        import cv2
        import numpy as np

        from services.perception.calibrate import BoardSpec, BoardViews, CalibrateError
        from services.perception.calibration import save_calibration
        from services.perception.camera import CameraError, open_camera, parse_source
        from shared import configfile
        from shared.config import ConfigError

        cfg = opts.load()
        try:
            sx, sy = (int(v) for v in squares.lower().split("x"))
        except ValueError:
            _fail(f"--squares is COLSxROWS, e.g. 7x5, got {squares!r}")
        spec = BoardSpec(sx, sy, square_mm / 1000.0, marker_mm / 1000.0, dictionary)
        try:
            views = BoardViews(spec)
            if images is not None:
                files = sorted(p for p in images.iterdir() if p.suffix.lower() in (".png", ".jpg", ".jpeg", ".bmp"))
                if not files:
                    _fail(f"no png/jpg images in {images}")
                for f in files:
                    img = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
                    if img is None:
                        _fail(f"cannot read image {f}")
                    views.add(img)
            else:
                _live_views(views, cfg, source or cfg.camera.source, frames, every_s, timeout_s, open_camera,
                            parse_source)
            cal = views.calibrate()
        except (CalibrateError, CameraError) as e:
            _fail(str(e))
        save_calibration(out, cal.K, cal.dist, cal.size)
        result = {
            "file": str(out), "rms_px": round(cal.rms_px, 4), "views_used": cal.views_used,
            "views_seen": cal.views_seen, "size": list(cal.size),
            "fx": cal.K[0, 0], "fy": cal.K[1, 1], "cx": cal.K[0, 2], "cy": cal.K[1, 2], "dist": cal.dist.tolist(),
        }
        if as_json:
            typer.echo(json.dumps(result))
        else:
            typer.echo(f"{cal.views_used} of {cal.views_seen} views used; reprojection error {cal.rms_px:.3f} px")
            typer.echo(f"fx {cal.K[0, 0]:.1f}  fy {cal.K[1, 1]:.1f}  cx {cal.K[0, 2]:.1f}  cy {cal.K[1, 2]:.1f}  "
                       f"dist {np.array2string(cal.dist, precision=4)}  → {out}")
            if cal.rms_px > 1.0:
                typer.echo("warning: over 1 px: refocus, light the board evenly, or check --square-mm", err=True)
        if write_config is not None:
            try:
                rel = out.resolve()
                configfile.update(write_config, {"camera": {
                    "calibration_file": str(rel), "width": cal.size[0], "height": cal.size[1]}})
            except ConfigError as e:
                _fail(str(e))
            typer.echo(f"camera.calibration_file = {rel} written into {write_config}", err=True)

    @cal_app.command("plate")
    @common_options
    def calibrate_plate(
        source: Optional[str] = typer.Option(None, help="zenoh | opencv:INDEX (default: camera.source)"),
        frames: int = typer.Option(30, help="frames to average"),
        timeout_s: float = typer.Option(20.0, "--timeout-s", help="give up after this long"),
        write_config: Optional[Path] = typer.Option(
            None, "--write-config", help="write the tag offsets into this TOML config (after confirmation)"
        ),
        yes: bool = typer.Option(False, "--yes", "-y", help="write without asking"),
        opts: Options = BUS_OPTIONS,
        as_json: bool = typer.Option(False, "--json", help="print the result as one JSON object"),
    ):
        """With the plate at rest (level, neutral): the tags' poses, the plate's roll/pitch/yaw, the tag offsets."""
        import json
        import math

        from services.perception.calibrate import plate_calibration, plate_updates
        from services.perception.calibration import intrinsics
        from services.perception.camera import CameraError
        from shared import configfile
        from shared.config import ConfigError
        from shared.kinematics import neutral_plate_height_m

        cfg = opts.load()
        cam = cfg.camera
        try:
            intr = intrinsics(cam, base_dir=opts.config.parent if opts.config else None)
            top, base = _tag_sightings(cfg, intr, source or cam.source, frames, timeout_s)
            cal = plate_calibration(top, base, cam, neutral_plate_height_m(cfg.geometry, cfg.actuation.servos))
        except (ValueError, CameraError) as e:  # CalibrationError and CalibrateError are ValueErrors
            _fail(str(e))
        deg = [math.degrees(a) for a in cal.plate_rpy_rad]
        result = {
            "sightings": cal.sightings, "spread_mm": round(cal.spread_m * 1000, 2),
            "top_tag_cam_m": cal.top_tag_cam[1].round(4).tolist(), "base_tag_cam_m": cal.base_tag_cam[1].round(4).tolist(),
            "plate_rpy_deg": [round(d, 3) for d in deg],
            "top_tag_xy_m": list(cal.top_tag_xy_m), "top_tag_above_plate_m": cal.top_tag_above_plate_m,
            "configured": {"top_tag_xy_m": list(cam.top_tag_xy_m), "top_tag_above_plate_m": cam.top_tag_above_plate_m},
        }
        if as_json:
            typer.echo(json.dumps(result))
        else:
            typer.echo(f"{cal.sightings} sightings of both tags (top tag scatter {cal.spread_m * 1000:.2f} mm)")
            typer.echo(f"top tag at {result['top_tag_cam_m']} m, base tag at {result['base_tag_cam_m']} m (camera frame)")
            typer.echo(f"plate against the base: roll {deg[0]:+.2f}°  pitch {deg[1]:+.2f}°  yaw {deg[2]:+.2f}°")
            typer.echo(
                f"top tag on the plate: xy ({cal.top_tag_xy_m[0]:+.4f}, {cal.top_tag_xy_m[1]:+.4f}) m, "
                f"{cal.top_tag_above_plate_m * 1000:+.1f} mm above it (configured ({cam.top_tag_xy_m[0]:+.4f}, "
                f"{cam.top_tag_xy_m[1]:+.4f}), {cam.top_tag_above_plate_m * 1000:+.1f} mm)"
            )
        if max(abs(d) for d in deg[:2]) > 2.0:
            typer.echo("warning: the plate is tilted over 2° against the base: is it at rest and level "
                       "(`softstewart servo neutral`)?", err=True)
        if write_config is None:
            return
        updates = plate_updates(cal)
        try:
            configfile.planned(write_config, updates)
        except ConfigError as e:
            _fail(str(e))
        if not yes and not typer.confirm(f"write the tag offsets into {write_config}?", default=True):
            raise typer.Exit(1)
        configfile.update(write_config, updates)
        typer.echo(f"camera.top_tag_xy_m and camera.top_tag_above_plate_m written into {write_config}", err=True)


def _live_views(views, cfg, src, frames, every_s, timeout_s, open_camera, parse_source) -> None:
    """Keep a view of the board every ``every_s`` until ``frames`` are kept (or the timeout)."""
    import time

    kind, _ = parse_source(src)
    session = cliutil.session(cfg, identity="perception") if kind == "zenoh" else None
    try:
        camera = open_camera(src, cfg.camera, session=session, rig=cfg.bus.rig)
        try:
            t_end, last = time.monotonic() + timeout_s, -1e9
            while len(views.obj) < frames and time.monotonic() < t_end:
                f = camera.read(timeout_s=1.0)
                if f is None or time.monotonic() - last < every_s:
                    continue
                n = views.add(f.image)
                if n >= views.min_corners:
                    last = time.monotonic()
                    typer.echo(f"view {len(views.obj)}/{frames}: {n} corners", err=True)
        finally:
            camera.close()
    finally:
        if session is not None:
            session.close()


def _tag_sightings(cfg, intr, src, frames, timeout_s):
    """Poses of the top and base tags over ``frames`` camera frames."""
    import time

    from services.perception.calibration import Rectifier
    from services.perception.camera import open_camera, parse_source
    from services.perception.tags import TagTracker

    cam = cfg.camera
    kind, _ = parse_source(src)
    session = cliutil.session(cfg, identity="perception") if kind == "zenoh" else None
    top, base = [], []
    try:
        camera = open_camera(src, cam, session=session, rig=cfg.bus.rig)
        rect = Rectifier(intr.K, intr.dist, (cam.width, cam.height))
        tracker = TagTracker(cam, cfg.perception, intr.K)
        try:
            t_end, n = time.monotonic() + timeout_s, 0
            while n < frames and time.monotonic() < t_end:
                f = camera.read(timeout_s=1.0)
                if f is None:
                    continue
                n += 1
                found = tracker.detect(rect.view(f.image))
                if cam.top_tag_id in found:
                    top.append(found[cam.top_tag_id])
                if cam.base_tag_id in found:
                    base.append(found[cam.base_tag_id])
        finally:
            tracker.close()
            camera.close()
    finally:
        if session is not None:
            session.close()
    return top, base
