"""CLI commands of the actuation area: `softstewart actuation` and `softstewart teleop`.

softstewart actuation --port /dev/ttyUSB0   [--preset P] [--config F] [--set K=V] [--connect EP] [--rig R]
softstewart teleop [--rate 20]              (keys on a TTY; lines "ROLL PITCH [SECONDS]" otherwise)
softstewart servo scan|read|torque off|set-id|set-baud|neutral [--write-config F]   (bring-up, no bus)
"""

from __future__ import annotations

import threading
from pathlib import Path
from typing import Optional

import typer

from services import cliutil
from services.cliutil import BUS_OPTIONS, CONFIG_OPTIONS, Options, common_options
from services.cliutil import fail as _fail
from services.cliutil import stop_on_signals as _signals


def register(app: typer.Typer) -> None:
    @app.command()
    @common_options
    def actuation(
        port: str = typer.Option("", help="serial device of the servo bus (or the sim's --servo-link path)"),
        opts: Options = BUS_OPTIONS,
        sim_clock: bool = typer.Option(
            False, "--sim-clock", help="time watchdogs on the sim's published clock"
        ),
        verbose: bool = typer.Option(False, "--verbose", "-v", help="log every alert and the counters"),
    ):
        """Drive the six servos from commands: smoothing, IK, limits, watchdog, torque off on exit."""
        from services.actuation.service import serve
        from services.actuation.servo_bus import ServoBusError
        from services.cliutil import setup_logging
        from shared.bus import BusError

        cfg = opts.load()
        setup_logging("info" if verbose else "warning")
        stop = threading.Event()
        _signals(stop)
        try:
            rc = serve(
                cfg,
                port or cfg.actuation.port,
                list(cfg.bus.connect),
                cfg.bus.rig,
                stop,
                sim_clock=sim_clock,
            )
        except (ServoBusError, BusError) as e:
            _fail(str(e))
        raise typer.Exit(rc)

    @app.command()
    @common_options
    def teleop(
        rate: float = typer.Option(20.0, help="publish rate (Hz)"),
        opts: Options = BUS_OPTIONS,
    ):
        """Publish roll/pitch commands from the keyboard (arrows/WASD, space levels, q quits) or stdin lines."""
        import time

        from services.actuation import teleop as tele
        from shared import schemas
        from shared.bus import Publisher

        if not rate > 0:
            _fail("--rate must be > 0")
        cfg = opts.load()
        stop = threading.Event()
        _signals(stop)
        session = cliutil.session(cfg, identity="teleop")
        with session:
            pub = Publisher(session, "command", cfg.bus.rig)
            time.sleep(0.3)  # let the subscription reach us through the router
            sent = [0]

            def publish(action) -> None:
                pub.put(schemas.Command(action=(float(action[0]), float(action[1])), source="teleop"))
                sent[0] += 1

            rc = tele.run(publish, rate, stop)
            pub.close()
        typer.echo(f"teleop: {sent[0]} commands sent", err=True)
        raise typer.Exit(rc)

    servo_app = typer.Typer(
        help="Bring up the servos on one serial port (no bus needed): scan, read, torque off, set-id, "
        "set-baud, neutral. New XM430s answer as ID 1 at 57,600 baud.",
        no_args_is_help=True,
    )
    app.add_typer(servo_app, name="servo")

    def _servo_bus(opts, port, baud):
        """The config, and the port and line speed from the options (the config's where not given)."""
        cfg = opts.load()
        return cfg, port or cfg.actuation.port, baud or cfg.actuation.baud

    def _ids(cfg, ids):
        return list(ids) if ids else [s.id for s in cfg.actuation.servos]

    PortOpt = typer.Option("", "--port", help="serial device (default: the config's actuation.port)")
    BaudOpt = typer.Option(0, "--baud", help="line speed, bit/s (default: the config's actuation.baud)")
    IdsOpt = typer.Option([], "--id", help="servo ID (repeatable; default: the config's six)")

    def _run(fn):
        from services.actuation.servo_bus import ServoBusError

        try:
            return fn()
        except ServoBusError as e:
            _fail(str(e))

    @servo_app.command("scan")
    @common_options
    def servo_scan(
        port: str = PortOpt,
        baud: list[int] = typer.Option([], "--baud", help="only these speeds (repeatable; default: all eight)"),
        opts: Options = CONFIG_OPTIONS,
        as_json: bool = typer.Option(False, "--json", help="one JSON object"),
    ):
        """Find every servo on the port: a broadcast ping at each baud rate (model, firmware)."""
        import json

        from services.actuation import servo_tools as st

        cfg = opts.load()
        port = port or cfg.actuation.port
        bauds = [b for b in baud] or list(st.BAUD_RATES_BPS.values())
        for b in bauds:
            _run(lambda b=b: st.baud_register(b))
        found, warnings = _run(lambda: st.scan(port, bauds))
        if as_json:
            typer.echo(json.dumps({"port": port, "servos": [{**vars(f), "model_name": f.model_name} for f in found],
                                   "warnings": warnings}))
        else:
            for f in found:
                typer.echo(f"id {f.id:3d}  {f.baud:8d} baud  {f.model_name} (model {f.model}), firmware {f.firmware}")
            for w in warnings:
                typer.echo(f"warning: {w}", err=True)
            want = {s.id for s in cfg.actuation.servos}
            at = {f.id for f in found if f.baud == cfg.actuation.baud}
            if not found:
                typer.echo(f"no servo answers on {port} at any baud rate (power? cable? the U2D2's TTL/485 switch?)")
            elif want - at:
                typer.echo(
                    f"the config wants IDs {sorted(want)} at {cfg.actuation.baud} baud; missing there: "
                    f"{sorted(want - at)} (fix with `softstewart servo set-id` / `set-baud`)"
                )
        if not found:
            raise typer.Exit(1)

    @servo_app.command("read")
    @common_options
    def servo_read(
        port: str = PortOpt,
        baud: int = BaudOpt,
        ids: list[int] = IdsOpt,
        opts: Options = CONFIG_OPTIONS,
        as_json: bool = typer.Option(False, "--json", help="one JSON object per servo, one per line"),
    ):
        """Position, current, voltage, temperature, hardware errors and torque of each servo (torque untouched)."""
        import json

        from services.actuation import servo_tools as st

        cfg, port, baud = _servo_bus(opts, port, baud)
        states = _run(lambda: st.read_servos(port, baud, _ids(cfg, ids)))
        for s in states:
            if as_json:
                typer.echo(json.dumps(s.as_dict()))
            else:
                typer.echo(
                    f"id {s.id:3d}  {s.position_ticks:8d} ticks  {s.current_ma:7.1f} mA  {s.voltage_v:4.1f} V  "
                    f"{s.temperature_c:3d} °C  torque {'ON ' if s.torque_on else 'off'}  "
                    f"error: {st.hw_error_text(s.hw_error)}"
                )
        if any(s.hw_error for s in states):
            raise typer.Exit(1)

    torque_app = typer.Typer(help="Servo torque (only off: actuation alone turns it on).", no_args_is_help=True)
    servo_app.add_typer(torque_app, name="torque")

    @torque_app.command("off")
    @common_options
    def servo_torque_off(
        port: str = PortOpt,
        baud: int = BaudOpt,
        ids: list[int] = IdsOpt,
        opts: Options = CONFIG_OPTIONS,
    ):
        """Torque off on every servo (each tried even if another fails): the plate goes limp."""
        from services.actuation import servo_tools as st

        cfg, port, baud = _servo_bus(opts, port, baud)
        errors = _run(lambda: st.torque_off(port, baud, _ids(cfg, ids)))
        for e in errors:
            typer.echo(f"error: {e}", err=True)
        if errors:
            raise typer.Exit(2)
        typer.echo(f"torque off: servos {', '.join(map(str, _ids(cfg, ids)))}")

    @servo_app.command("set-id")
    @common_options
    def servo_set_id(
        old: int = typer.Argument(..., help="the servo's present ID (a new XM430: 1)"),
        new: int = typer.Argument(..., help="the ID it gets (1..6 for the struts, in strut order)"),
        port: str = PortOpt,
        baud: int = typer.Option(0, "--baud", help="its present line speed (a new XM430: 57600; default: the config's)"),
        opts: Options = CONFIG_OPTIONS,
    ):
        """Give one servo a new ID (stored in its EEPROM; torque off first). Connect servos one at a time."""
        from services.actuation import servo_tools as st

        cfg, port, baud = _servo_bus(opts, port, baud)
        _run(lambda: st.set_id(port, baud, old, new))
        typer.echo(f"servo {old} is now ID {new} (at {baud} baud)")

    @servo_app.command("set-baud")
    @common_options
    def servo_set_baud(
        new_baud: int = typer.Argument(..., help="the new line speed, bit/s (the rig: 1000000)"),
        port: str = PortOpt,
        baud: int = typer.Option(0, "--baud", help="their present line speed (new XM430s: 57600)"),
        ids: list[int] = IdsOpt,
        opts: Options = CONFIG_OPTIONS,
    ):
        """Move servos to another baud rate (EEPROM; torque off first) and check they answer there."""
        from services.actuation import servo_tools as st

        cfg, port, baud = _servo_bus(opts, port, baud)
        _run(lambda: st.set_baud(port, baud, _ids(cfg, ids), new_baud))
        typer.echo(f"servos {', '.join(map(str, _ids(cfg, ids)))} now at {new_baud} baud")

    @servo_app.command("neutral")
    @common_options
    def servo_neutral(
        port: str = PortOpt,
        baud: int = BaudOpt,
        write_config: Optional[Path] = typer.Option(
            None, "--write-config", help="write the neutral ticks into this TOML config (after confirmation)"
        ),
        yes: bool = typer.Option(False, "--yes", "-y", help="do not wait for Enter or ask before writing"),
        opts: Options = CONFIG_OPTIONS,
        as_json: bool = typer.Option(False, "--json", help="print {id: ticks} as one JSON object"),
    ):
        """Torque off; level the plate by hand; the present positions become each servo's neutral ticks."""
        import json

        from services.actuation import servo_tools as st
        from shared import configfile
        from shared.config import ConfigError

        cfg, port, baud = _servo_bus(opts, port, baud)
        ids = _ids(cfg, [])
        errors = _run(lambda: st.torque_off(port, baud, ids))
        if errors:
            _fail("; ".join(errors))
        if not yes:
            typer.echo("torque is off: level the plate by hand (a spirit level on it), hold it, then press Enter")
            input()
        ticks = _run(lambda: st.neutral_positions(port, baud, ids))
        if as_json:
            typer.echo(json.dumps({str(k): v for k, v in ticks.items()}))
        else:
            for i, t in ticks.items():
                old = next(s.neutral_ticks for s in cfg.actuation.servos if s.id == i)
                typer.echo(f"id {i:3d}  neutral {t:8d} ticks  (was {old}, {t - old:+d})")
        if write_config is None:
            return
        target = write_config
        try:
            updates = st.neutral_updates(cfg, ticks)
            configfile.planned(target, updates)
        except (ConfigError, st.ServoBusError) as e:
            _fail(str(e))
        if not yes and not typer.confirm(f"write these neutral ticks into {target}?", default=True):
            raise typer.Exit(1)
        configfile.update(target, updates)
        typer.echo(f"wrote actuation.servos neutral_ticks into {target}", err=True)
