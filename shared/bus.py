"""Zenoh session and typed publish/subscribe helpers.

Every process other than the router is a *client* of one router (peers do not
relay for each other). Multicast scouting is off: endpoints are explicit, so a
process on another machine joins by pointing ``--connect`` at the router.

Subscribers decode on zenoh's thread and only hand over values; a payload that
fails to decode (garbage, wrong type, wrong version) is counted and dropped,
never raised into the callback.
"""

from __future__ import annotations

import json
import logging
import os
import re
import threading
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Generic, TypeVar

import msgspec
import zenoh

from shared import schemas
from shared.topics import Topic, liveliness_key, topic

M = TypeVar("M", bound=schemas.Msg)

DEFAULT_CONNECT = "tcp/127.0.0.1:7447"

# The environment variables every service and CLI command reads (see services/cliutil.py):
ENV_CONNECT = "SOFTSTEWART_CONNECT"  # router endpoint(s), space-separated; beats the config's bus.connect
ENV_RIG = "SOFTSTEWART_RIG"  # rig namespace; beats the config's bus.rig
ENV_ZENOH_CONFIG = "SOFTSTEWART_ZENOH_CONFIG"  # a zenoh config file, or a profile directory
ENV_ZENOH_CONFIG_NATIVE = "ZENOH_CONFIG"  # zenoh's own variable, read when ours is unset
PROFILE_SUFFIX = ".json5"

_RUST_LOCATION = re.compile(r"\s+at\s+\S+\.rs:\d+(:\d+)?\.?")


class BusError(RuntimeError):
    """The bus could not be reached or used (no router, bad endpoint)."""


def zenoh_error_text(e: BaseException) -> str:
    """Zenoh's error message without the Rust source location it ends with."""
    return _RUST_LOCATION.sub("", str(e)).strip()


def zenoh_config_path(explicit: str | os.PathLike | None = None, identity: str = "cli") -> Path | None:
    """The zenoh config file this process uses, or None for zenoh's defaults.

    ``explicit`` (``--zenoh-config``), else ``$SOFTSTEWART_ZENOH_CONFIG``, else
    ``$ZENOH_CONFIG``. A directory is a *profile*: one ``<identity>.json5`` per
    process (router, learner, teleop, supervisor, cli, ...), so one variable
    serves every process started on a machine, each with its own credentials.
    """
    raw = explicit or os.environ.get(ENV_ZENOH_CONFIG) or os.environ.get(ENV_ZENOH_CONFIG_NATIVE)
    if not raw:
        return None
    path = Path(raw).expanduser()
    if path.is_dir():
        path = path / f"{identity}{PROFILE_SUFFIX}"
        if not path.is_file():
            raise BusError(
                f"zenoh profile {raw} has no {path.name} for the identity {identity!r} "
                "(softstewart lab-profile DIR writes one per identity)"
            )
    elif not path.is_file():
        raise BusError(f"zenoh config {raw} does not exist (--zenoh-config, ${ENV_ZENOH_CONFIG} or ${ENV_ZENOH_CONFIG_NATIVE})")
    return path


def _resolve_beside(conf: zenoh.Config, path: Path, key: str) -> None:
    """A relative file name in the config at ``key`` is taken relative to the config file, not the cwd."""
    try:
        value = json.loads(conf.get_json(key))
    except (zenoh.ZError, ValueError, TypeError):
        return
    if isinstance(value, str) and value and not os.path.isabs(value):
        conf.insert_json5(key, json.dumps(str((path.parent / value).resolve())))


def make_config(
    mode: str = "client",
    connect: Iterable[str] = (DEFAULT_CONNECT,),
    listen: Iterable[str] = (),
    zenoh_config: str | os.PathLike | None = None,
    identity: str = "cli",
) -> zenoh.Config:
    """A zenoh config: the user's file (auth, TLS, access control) first, then the project's settings.

    The project's settings are the mode, the endpoints and multicast scouting off,
    so a file cannot move a process onto another router by accident.
    """
    if mode not in ("client", "peer", "router"):
        raise BusError(f"zenoh mode must be client, peer or router, got {mode!r}")
    path = zenoh_config_path(zenoh_config, identity)
    try:
        conf = zenoh.Config.from_file(str(path)) if path else zenoh.Config()
    except zenoh.ZError as e:
        raise BusError(f"bad zenoh config {path}: {zenoh_error_text(e)}") from None
    if path is not None:
        _resolve_beside(conf, path, "transport/auth/usrpwd/dictionary_file")
    conf.insert_json5("mode", json.dumps(mode))
    connect = [c for c in connect if c]
    listen = [x for x in listen if x]
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    conf.insert_json5("scouting/multicast/enabled", "false")
    if mode == "client":
        # fail fast instead of retrying forever when no router is there
        conf.insert_json5("connect/timeout_ms", "2000")
        conf.insert_json5("connect/exit_on_failure", "true")
    return conf


def open_session(
    connect: Iterable[str] = (DEFAULT_CONNECT,),
    mode: str = "client",
    listen: Iterable[str] = (),
    zenoh_config: str | os.PathLike | None = None,
    identity: str = "cli",
) -> zenoh.Session:
    """Open a zenoh session; a missing router is a clear ``BusError``, not a traceback.

    ``identity`` picks this process's file in a profile directory (see ``zenoh_config_path``).
    """
    connect = tuple(connect)
    conf = make_config(mode, connect, listen, zenoh_config, identity)
    try:
        return zenoh.open(conf)
    except zenoh.ZError as e:
        where = ", ".join(connect) or "(no endpoint)"
        if mode == "router":
            raise BusError(f"cannot open a router on {', '.join(listen)}: {zenoh_error_text(e)}") from None
        raise BusError(
            f"cannot reach a zenoh router at {where} (zenoh: {zenoh_error_text(e)}). Start one with "
            "`softstewart router`, pass --connect tcp/HOST:PORT (or set "
            f"${ENV_CONNECT}); with a lab profile, check this identity's user and password"
        ) from None


class Publisher(Generic[M]):
    """Typed publisher for one topic; fills ``seq`` and ``stamp_ns`` when left at 0."""

    def __init__(self, session: zenoh.Session, name: str, rig: str, clock: Callable[[], int] = time.time_ns):
        self.topic: Topic = topic(name)
        self.key = self.topic.key(rig)
        self._pub = session.declare_publisher(self.key)
        self._enc = msgspec.msgpack.Encoder()
        self._seq = 0
        self._clock = clock
        self._lock = threading.Lock()

    def put(self, msg: M, seal: Callable[[M], M] | None = None) -> M:
        """Publish ``msg`` (``seq`` and ``stamp_ns`` filled in when 0) and return what went out.

        ``seal`` (optional) maps the filled-in message to the one sent, such as ``shared.runkey.seal``
        with the run's key: it runs after ``seq`` is set, so a MAC it adds covers the sequence number.
        """
        if not isinstance(msg, self.topic.type):
            raise TypeError(f"topic {self.topic.name} carries {self.topic.type.__name__}, got {type(msg).__name__}")
        with self._lock:
            self._seq += 1
            fields = {}
            if msg.seq == 0:
                fields["seq"] = self._seq
            if msg.stamp_ns == 0:
                fields["stamp_ns"] = self._clock()
            if fields:
                msg = msgspec.structs.replace(msg, **fields)
            if seal is not None:
                msg = seal(msg)
            self._pub.put(self._enc.encode(msg))
        return msg

    def close(self) -> None:
        try:
            self._pub.undeclare()
        except Exception:  # already closed with the session
            pass


class Subscriber(Generic[M]):
    """Typed subscriber: decodes, counts and drops bad payloads, keeps the latest value.

    ``on_msg`` (optional) runs on zenoh's thread: keep it to a hand-over (a queue
    put, an Event set). ``latest()`` and ``wait_next()`` serve the service's own thread.
    """

    def __init__(
        self,
        session: zenoh.Session,
        name: str,
        rig: str,
        on_msg: Callable[[M], None] | None = None,
    ):
        self.topic: Topic = topic(name)
        self.key = self.topic.key(rig)
        self._dec = msgspec.msgpack.Decoder(self.topic.type)
        self._on_msg = on_msg
        self._cond = threading.Condition()
        self._latest: M | None = None
        self._latest_t = 0.0
        self.received = 0
        self.dropped = 0
        self.last_error = ""
        self._sub = session.declare_subscriber(self.key, self._handle)

    def _handle(self, sample: zenoh.Sample) -> None:
        try:
            msg = self._dec.decode(sample.payload.to_bytes())
        except (msgspec.DecodeError, ValueError, TypeError) as e:
            with self._cond:
                self.dropped += 1
                self.last_error = f"{self.topic.name}: {e}"
            return
        with self._cond:
            self._latest = msg
            self._latest_t = time.monotonic()
            self.received += 1
            self._cond.notify_all()
        if self._on_msg is not None:
            try:
                self._on_msg(msg)
            except Exception as e:  # a callback bug must not kill zenoh's thread
                with self._cond:
                    self.last_error = f"{self.topic.name} callback: {e!r}"

    def latest(self, max_age_s: float | None = None) -> M | None:
        """The newest message, or None if none arrived (or it is older than ``max_age_s``)."""
        with self._cond:
            if self._latest is None:
                return None
            if max_age_s is not None and time.monotonic() - self._latest_t > max_age_s:
                return None
            return self._latest

    def age_s(self) -> float:
        with self._cond:
            return float("inf") if self._latest is None else time.monotonic() - self._latest_t

    def wait_next(self, timeout_s: float) -> M | None:
        """Block until a message newer than the current count arrives, or timeout (None)."""
        with self._cond:
            n = self.received
            if not self._cond.wait_for(lambda: self.received > n, timeout=timeout_s):
                return None
            return self._latest

    def close(self) -> None:
        try:
            self._sub.undeclare()
        except Exception:
            pass


def declare_alive(session: zenoh.Session, rig: str, service: str):
    """A liveliness token ``softstewart/<rig>/alive/<service>``; it vanishes when the process dies."""
    return session.liveliness().declare_token(liveliness_key(rig, service))


def close_all(*handles, token=None) -> None:
    """Close a service's publishers and subscribers (None skipped), then undeclare its liveliness
    token; a session already gone makes the undeclare fail, which on the way out does not matter."""
    for h in handles:
        if h is not None:
            h.close()
    if token is not None:
        try:
            token.undeclare()
        except Exception:
            pass


def alive_services(session: zenoh.Session, rig: str, timeout_s: float = 1.0) -> set[str]:
    """Names of the services whose liveliness tokens are present now."""
    out: set[str] = set()
    for reply in session.liveliness().get(liveliness_key(rig, "*"), timeout=timeout_s):
        if reply.ok is not None:
            out.add(str(reply.ok.key_expr).rsplit("/", 1)[-1])
    return out


def request(session: zenoh.Session, key: str, payload: dict, timeout_s: float = 2.0) -> dict:
    """One JSON request/reply on a queryable, with a deadline. Raises BusError if nobody answers."""
    replies = session.get(key, payload=json.dumps(payload).encode(), timeout=timeout_s)
    for reply in replies:
        if reply.ok is not None:
            return json.loads(reply.ok.payload.to_bytes())
        raise BusError(f"{key}: error reply {reply.err.payload.to_bytes()!r}")
    raise BusError(f"no answer from {key} within {timeout_s:.1f} s (is the service running?)")


def answer_requests(
    queryable,
    handle: Callable[[dict], dict],
    log: logging.Logger,
    refused: tuple[type[Exception], ...] = (ValueError,),
) -> None:
    """Answer every query waiting on ``queryable`` (``request``'s other end) without blocking.

    A query's payload, a JSON object, goes to ``handle``; the reply is ``{"ok": True, **handle(req)}``,
    or ``{"ok": False, "error": why}`` for a payload that is no JSON object or a request ``handle``
    refuses by raising one of ``refused``. Any other exception is logged and answered as an internal
    error: a bad request never takes the caller's loop down.
    """
    while (q := queryable.try_recv()) is not None:
        try:
            try:
                req = json.loads(q.payload.to_bytes()) if q.payload is not None else {}
                if not isinstance(req, dict):
                    raise ValueError("a request is a JSON object with an 'op'")
                rep = {"ok": True, **handle(req)}
            except (json.JSONDecodeError, *refused) as e:
                rep = {"ok": False, "error": str(e)}
            except Exception as e:
                log.exception("request failed")
                rep = {"ok": False, "error": f"internal error: {e!r}"}
            q.reply(q.key_expr, json.dumps(rep, default=str).encode())
        except Exception:  # the reply itself failed (a closing session, say)
            log.exception("cannot answer a request")
        finally:
            q.drop()


def encode(msg: schemas.Msg) -> bytes:
    return msgspec.msgpack.encode(msg)


def decode(name: str, payload: bytes) -> schemas.Msg:
    return msgspec.msgpack.decode(payload, type=topic(name).type)
