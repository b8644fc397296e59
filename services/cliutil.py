"""Helpers shared by the service commands: the common options, config from them, a bus session, clear failures.

Every command takes its common options from here, so each one has the same
name, help, default and environment variable everywhere:

    --preset NAME        the config preset (default: shared.config's)
    --config FILE        TOML merged over the preset
    --set KEY=VALUE      one config key (repeatable)
    --connect EP         router endpoint(s)           env SOFTSTEWART_CONNECT (space-separated)
    --rig NAME           rig namespace                env SOFTSTEWART_RIG
    --zenoh-config PATH  zenoh config file or profile env SOFTSTEWART_ZENOH_CONFIG, else ZENOH_CONFIG

Precedence, lowest first: preset < --config < --set < --connect/--rig/--zenoh-config
(each given as an option or, when it is not, by its environment variable).
Every failure a user can cause (no router, bad config key, unknown preset)
ends the command with one ``error: ...`` line and exit status 2.

A command takes them as one parameter, ``opts: Options = BUS_OPTIONS`` (all six) or
``= CONFIG_OPTIONS`` (the first three), under ``@common_options``: the options stand in that
parameter's place (and so in its place in ``--help``), and ``opts.load()`` is the Config.
"""

from __future__ import annotations

import functools
import inspect
import tomllib
from pathlib import Path
from typing import Annotated, Any, NamedTuple, Optional

import typer

from shared.bus import ENV_CONNECT, ENV_RIG, ENV_ZENOH_CONFIG, ENV_ZENOH_CONFIG_NATIVE

CONNECT_HELP = "zenoh endpoint(s) of the router (repeatable), e.g. tcp/HOST:7447 (default: the config's bus.connect)"
SET_HELP = "override a config key, KEY=VALUE with a TOML value (repeatable), e.g. learner.samples=64"

PresetOpt = Annotated[
    Optional[str], typer.Option("--preset", help="config preset: center, arbitrary, cpu, ... (default: center)")
]
ConfigOpt = Annotated[Optional[Path], typer.Option("--config", help="TOML config file merged over the preset")]
SetOpt = Annotated[Optional[list[str]], typer.Option("--set", help=SET_HELP)]
ConnectOpt = Annotated[Optional[list[str]], typer.Option("--connect", envvar=ENV_CONNECT, help=CONNECT_HELP)]
RigOpt = Annotated[
    Optional[str],
    typer.Option("--rig", envvar=ENV_RIG, help="rig namespace softstewart/<rig>/... (default: the config's bus.rig)"),
]
ZenohConfigOpt = Annotated[
    Optional[Path],
    typer.Option(
        "--zenoh-config",
        envvar=[ENV_ZENOH_CONFIG, ENV_ZENOH_CONFIG_NATIVE],
        help="zenoh config file (auth, TLS, access control), or a lab profile directory with one "
        "<identity>.json5 per process; applied before the project's own settings",
    ),
]


class Options(NamedTuple):
    """The common options one command was given (None: not given)."""

    preset: str | None = None
    config: Path | None = None
    set_: list[str] | None = None
    connect: list[str] | None = None
    rig: str | None = None
    zenoh_config: Path | None = None

    def load(self, extra: dict[str, Any] | None = None):
        """The Config these options name (``extra``: more keys, over ``--set``), or a clear error."""
        return load(self.preset, self.config, self.set_, self.connect, self.rig, extra, self.zenoh_config)


class _OptionSet(tuple):
    """Which of the common options a command takes: the default that marks its ``Options`` parameter."""


CONFIG_OPTIONS = _OptionSet(("preset", "config", "set_"))
BUS_OPTIONS = _OptionSet((*CONFIG_OPTIONS, "connect", "rig", "zenoh_config"))
_DECLARED = {
    "preset": PresetOpt, "config": ConfigOpt, "set_": SetOpt,
    "connect": ConnectOpt, "rig": RigOpt, "zenoh_config": ZenohConfigOpt,
}


def common_options(fn):
    """Put the common options of ``fn``'s parameter whose default is ``CONFIG_OPTIONS`` or ``BUS_OPTIONS``
    into its signature, in that parameter's place, and call ``fn`` with them gathered into an ``Options``
    (under ``@app.command()``: typer reads the signature this gives it)."""
    sig = inspect.signature(fn)
    marked = [p for p in sig.parameters.values() if isinstance(p.default, _OptionSet)]
    if len(marked) != 1:
        raise TypeError(f"{fn.__name__} needs one parameter defaulting to CONFIG_OPTIONS or BUS_OPTIONS")
    name, names = marked[0].name, marked[0].default
    params = []
    for p in sig.parameters.values():
        if p.name == name:
            params += [inspect.Parameter(n, p.kind, default=None, annotation=_DECLARED[n]) for n in names]
        elif isinstance(p.annotation, str):  # typer needs the types themselves, as it resolves them
            params.append(p.replace(annotation=eval(p.annotation, fn.__globals__)))
        else:
            params.append(p)

    @functools.wraps(fn)
    def command(**kw):
        kw[name] = Options(**{n: kw.pop(n) for n in names})
        return fn(**kw)

    command.__signature__ = sig.replace(parameters=params)
    command.__annotations__ = {p.name: p.annotation for p in params if p.annotation is not p.empty}
    return command


def fail(msg: str, code: int = 2):
    typer.echo(f"error: {msg}", err=True)
    raise typer.Exit(code)


def stop_on_signals(stop) -> None:
    """Set the ``threading.Event`` ``stop`` on SIGINT and SIGTERM (call from the main thread)."""
    import signal

    def handler(signum, frame):
        stop.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)


def parse_sets(sets: list[str] | None) -> dict[str, Any]:
    """``["a.b=3", "c=x"]`` → ``{"a.b": 3, "c": "x"}`` (values parsed as TOML, else kept as strings)."""
    out: dict[str, Any] = {}
    for item in sets or []:
        key, sep, raw = item.partition("=")
        key = key.strip()
        if not sep or not key:
            fail(f"--set expects KEY=VALUE, got {item!r}")
        try:
            out[key] = tomllib.loads(f"v = {raw.strip()}")["v"]
        except tomllib.TOMLDecodeError:
            out[key] = raw.strip()
    return out


def load(
    preset: str | None = None,
    config: Path | None = None,
    sets: list[str] | None = None,
    connect: list[str] | None = None,
    rig: str | None = None,
    extra: dict[str, Any] | None = None,
    zenoh_config: Path | None = None,
):
    """The Config from --preset/--config/--set (+ --connect, --rig, --zenoh-config), or a clear error."""
    from shared.config import ConfigError, load_config, preset_name

    over = parse_sets(sets)
    over.update(extra or {})
    if connect:
        # one env var holds several endpoints separated by spaces; click splits it already
        over["bus.connect"] = [ep for c in connect for ep in c.split()]
    if rig:
        over["bus.rig"] = rig
    if zenoh_config:
        over["bus.zenoh_config"] = str(zenoh_config)
    try:
        return load_config(preset_name(preset), config, over)
    except ConfigError as e:
        fail(str(e))


def session(cfg, identity: str = "cli", mode: str = "client", listen: list[str] | None = None):
    """A session to the config's router as ``identity`` (its file in a lab profile), or exit 2 with the reason."""
    from shared.bus import BusError, open_session

    try:
        return open_session(
            connect=cfg.bus.connect if mode == "client" else (),
            mode=mode,
            listen=listen or (),
            zenoh_config=cfg.bus.zenoh_config or None,
            identity=identity,
        )
    except BusError as e:
        fail(str(e))


LOG_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"  # one line format for every service's log


def setup_logging(level: str) -> None:
    """Log at ``level`` to stderr in the one format every service uses (what `softstewart logs` shows)."""
    import logging

    lvl = getattr(logging, level.upper(), None)
    if not isinstance(lvl, int):
        fail(f"unknown log level {level!r}; choose debug, info, warning or error")
    logging.basicConfig(level=lvl, format=LOG_FORMAT)
