"""Looking at the bus, as `ros2 topic list/echo/hz/pub` do, and the router.

softstewart router  [--listen tcp/0.0.0.0:7447]
softstewart topics
softstewart echo NAME [--count N]
softstewart hz NAME [--seconds S] [--json]
softstewart pub NAME JSON [--rate HZ] [--count N]
"""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import typer

from services import cliutil
from services.cliutil import (
    BUS_OPTIONS,
    ConfigOpt,
    Options,
    PresetOpt,
    SetOpt,
    ZenohConfigOpt,
    common_options,
)
from services.cliutil import fail as _fail
from services.cliutil import stop_on_signals as wait_for_signal


def _topic(name: str):
    from shared.topics import topic

    try:
        return topic(name)
    except KeyError as e:
        _fail(str(e.args[0]))


def register(app: typer.Typer) -> None:
    @app.command()
    def router(
        listen: list[str] = typer.Option(
            [], help="endpoint(s) to listen on (repeatable; default: the config's bus.listen)"
        ),
        preset: PresetOpt = None,
        config: ConfigOpt = None,
        set_: SetOpt = None,
        zenoh_config: ZenohConfigOpt = None,
    ):
        """Run the Zenoh router every other process connects to (a Python session in router mode).

        With a lab profile (--zenoh-config DIR, see `softstewart lab-profile`) it admits only
        the profile's identities and enforces its access control.
        """
        cfg = cliutil.load(preset, config, set_, zenoh_config=zenoh_config)
        listen = listen or list(cfg.bus.listen)
        stop = threading.Event()
        wait_for_signal(stop)
        session = cliutil.session(cfg, identity="router", mode="router", listen=listen)
        with session:
            typer.echo(f"router listening on {', '.join(listen)}", err=True)
            while not stop.wait(0.5):
                pass
        typer.echo("router stopped", err=True)

    @app.command("lab-profile")
    def lab_profile(
        directory: Path = typer.Argument(..., help="where to write the profile (one file per identity)"),
        force: bool = typer.Option(False, "--force", help="replace an existing profile (new passwords)"),
    ):
        """Write the lab profile: zenoh user/password identities and the router's access control.

        Give every process the directory (--zenoh-config DIR or SOFTSTEWART_ZENOH_CONFIG=DIR):
        only learner and teleop may then publish commands, only the supervisor schedules,
        setpoints and faults, only the CLI (and the learner) may call the supervisor.
        """
        from services.router.profile import IDENTITIES, write_profile

        try:
            files = write_profile(directory, force=force)
        except (OSError, FileExistsError) as e:
            _fail(str(e))
        typer.echo(f"lab profile in {directory}: {', '.join(IDENTITIES)} ({len(files)} files, mode 0600)")
        typer.echo(f"start the router with: softstewart router --listen tcp/0.0.0.0:7447 --zenoh-config {directory}")

    @app.command()
    def topics(json_out: bool = typer.Option(False, "--json", help="print the table as one JSON object")):
        """List the topic table: name, key expression suffix, message type and its fields."""
        import msgspec

        from shared.topics import TOPICS

        rows = {}
        for t in TOPICS.values():
            fields = {f.name: _type_name(f.type) for f in msgspec.structs.fields(t.type)}
            rows[t.name] = {
                "key": f"softstewart/<rig>/{t.suffix}",
                "type": t.type.__name__,
                "doc": t.doc,
                "fields": fields,
            }
        if json_out:
            typer.echo(json.dumps(rows))
            return
        for name, r in rows.items():
            typer.echo(f"{name:14s} {r['key']:40s} {r['type']}  — {r['doc']}")
            typer.echo("    " + ", ".join(f"{k}: {v}" for k, v in r["fields"].items()))

    @app.command()
    @common_options
    def echo(
        name: str = typer.Argument(..., help="topic name (see `softstewart topics`)"),
        count: int = typer.Option(0, help="stop after N messages (0: until Ctrl-C)"),
        timeout: float = typer.Option(0.0, help="give up after this many seconds (0: never)"),
        opts: Options = BUS_OPTIONS,
    ):
        """Print decoded messages of a topic as JSON lines."""
        import queue

        from shared.bus import Subscriber
        from shared.schemas import to_dict

        _topic(name)
        q: queue.Queue = queue.Queue(maxsize=10_000)
        stop = threading.Event()
        wait_for_signal(stop)
        cfg = opts.load()
        rig = cfg.bus.rig
        session = cliutil.session(cfg)
        with session:
            sub = Subscriber(session, name, rig, on_msg=lambda m: q.put_nowait(m) if not q.full() else None)
            n, t0 = 0, time.monotonic()
            while not stop.is_set() and (count == 0 or n < count):
                if timeout and time.monotonic() - t0 > timeout:
                    break
                try:
                    msg = q.get(timeout=0.2)
                except queue.Empty:
                    continue
                typer.echo(json.dumps(to_dict(msg)))
                n += 1
            if sub.dropped:
                typer.echo(f"dropped {sub.dropped} undecodable payload(s): {sub.last_error}", err=True)
            sub.close()
        if count and n < count:
            raise typer.Exit(1)

    @app.command()
    @common_options
    def hz(
        name: str = typer.Argument(..., help="topic name"),
        seconds: float = typer.Option(3.0, help="measurement window"),
        json_out: bool = typer.Option(False, "--json", help='print {"topic", "hz", "count"}'),
        opts: Options = BUS_OPTIONS,
    ):
        """Measure a topic's message rate over a window."""
        from shared.bus import Subscriber

        _topic(name)
        stamps: list[float] = []
        cfg = opts.load()
        rig = cfg.bus.rig
        session = cliutil.session(cfg)
        with session:
            sub = Subscriber(session, name, rig, on_msg=lambda m: stamps.append(time.monotonic()))
            time.sleep(seconds)
            sub.close()
        n = len(stamps)
        rate = (n - 1) / (stamps[-1] - stamps[0]) if n >= 2 and stamps[-1] > stamps[0] else 0.0
        out = {"topic": name, "hz": round(rate, 3), "count": n, "dropped": sub.dropped}
        typer.echo(
            json.dumps(out) if json_out else f"{name}: {rate:.2f} Hz over {n} messages ({seconds:.1f} s)"
        )

    @app.command()
    @common_options
    def pub(
        name: str = typer.Argument(..., help="topic name"),
        message: str = typer.Argument(..., help="message as JSON, e.g. '{\"action\": [0.2, 0.0]}'"),
        rate: float = typer.Option(0.0, help="repeat at this rate (Hz); 0: once"),
        count: int = typer.Option(1, help="number of messages (with --rate; 0: until Ctrl-C)"),
        identity: str = typer.Option(
            "cli", help="identity to publish as (its file in a lab profile), e.g. teleop for commands"
        ),
        opts: Options = BUS_OPTIONS,
    ):
        """Publish a message given as JSON, validated against the topic's schema (seq/stamp_ns filled in)."""
        import msgspec

        from shared.bus import Publisher
        from shared.schemas import from_dict

        t = _topic(name)
        try:
            fields = json.loads(message)
            if not isinstance(fields, dict):
                raise ValueError("expected a JSON object")
            msg = from_dict(t.type, fields)
        except ValueError as e:
            _fail(f"message does not fit {t.type.__name__}: {e}")
        stop = threading.Event()
        wait_for_signal(stop)
        cfg = opts.load()
        rig = cfg.bus.rig
        session = cliutil.session(cfg, identity=identity)
        with session:
            p = Publisher(session, name, rig)
            time.sleep(0.3)  # let the subscription propagate through the router
            n = 0
            period = 1.0 / rate if rate > 0 else 0.0
            next_t = time.monotonic()
            while not stop.is_set():
                p.put(msgspec.structs.replace(msg, seq=0, stamp_ns=0))
                n += 1
                if period == 0 or (count and n >= count):
                    break
                next_t += period
                stop.wait(max(0.0, next_t - time.monotonic()))
            time.sleep(0.1)
        typer.echo(f"published {n} {name} message(s)", err=True)


def _type_name(tp) -> str:
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


if __name__ == "__main__":  # pragma: no cover
    _app = typer.Typer()
    register(_app)
    _app()
