"""Record bus topics into an MCAP file, and put a recording back on the bus at its own pace.

``Recorder``: one raw subscriber per topic hands (topic, receive time, payload)
to a queue on zenoh's thread (camera frames thinned to ``frame_hz`` there, before
they are copied, on a grid of receive times so the rate is kept on average); a writer thread decodes (bad payloads are counted
and dropped, as everywhere), converts (services/recorder/mcapio.py) and writes,
so a slow disk or PNG encoding never blocks the bus. ``log_time`` is the
receive time, ``publish_time`` the message's own stamp, ``sequence`` its seq.
On a topic with one publisher a gap in the seqs that arrive is counted as lost
on the way (the bus drops a congested publisher's messages rather than wait).

``replay``: reads the messages in log-time order and publishes each when its
log time, relative to the first, has passed (divided by ``speed``), with its
stamps moved to now by one offset so that differences stay as recorded.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from pathlib import Path

import msgspec

from services.recorder import mcapio
from shared.topics import ONE_PUBLISHER, TOPICS, topic

log = logging.getLogger("softstewart.recorder")

# payload bytes waiting for the writer: about 70 of the sim's frames, so a writer that falls behind drops
# (and counts) frames instead of growing without bound, and finishes the file within a second or two of a stop
QUEUE_BYTES = 64 << 20


# at a stop, the writer writes what is queued for at most this long and counts the rest as dropped: a
# starved recorder (niced, on a busy host) still finishes its file before the launcher's SIGKILL (10 s)
DRAIN_S = 5.0

ZSTD_LEVEL = 1  # halves the recorder's CPU on camera frames against level 3, for about a quarter more bytes


def use_fast_zstd() -> None:
    """Make mcap's Writer compress its chunks at ``ZSTD_LEVEL`` (it calls ``zstandard.compress`` at the
    default level 3 and has no option for it). One compressor: call it from one writer thread at a time."""
    import mcap.writer as mw
    import zstandard

    if getattr(mw, "zstandard", None) is not zstandard:
        return  # already done, or an mcap that compresses differently: leave it be

    class Zstd:
        compressor = zstandard.ZstdCompressor(level=ZSTD_LEVEL)

        @staticmethod
        def compress(data: bytes) -> bytes:
            return Zstd.compressor.compress(data)

    mw.zstandard = Zstd


class Thinner:
    """Keeps messages at most ``hz`` a second (0: all) on a grid of their times, so the rate holds on average
    whatever the jitter: one is due a period after the last was due, or, after a gap, a period after it."""

    def __init__(self, hz: float):
        if hz < 0:
            raise ValueError(f"frame rate must be >= 0 (0: every frame), got {hz}")
        self.period_ns = int(1e9 / hz) if hz > 0 else 0
        self.due_ns: int | None = None
        self.thinned = 0  # left out to keep the rate (not a loss: asked for)

    def keep(self, t_ns: int) -> bool:
        if not self.period_ns:
            return True
        if self.due_ns is not None and t_ns < self.due_ns:
            self.thinned += 1
            return False
        due = (self.due_ns if self.due_ns is not None else t_ns) + self.period_ns
        self.due_ns = due if due > t_ns else t_ns + self.period_ns
        return True


class SeqGaps:
    """Counts the messages of one publisher that never arrived, from the gaps in the seqs that did.

    ``skipped``: messages that arrived since the last one seen but were not written (thinned, dropped,
    unreadable), so not lost. A seq at or below the last one is a publisher that started
    again (its seq counts from 1): nothing is counted lost across it.
    """

    def __init__(self):
        self.last: int | None = None
        self.lost = 0

    def see(self, seq: int, skipped: int = 0) -> None:
        if self.last is not None and seq > self.last:
            self.lost += max(0, seq - self.last - 1 - skipped)
        self.last = seq


class Recorder:
    def __init__(self, session, rig: str, names: list[str], path: Path, frame_format: str = "raw",
                 frame_hz: float = 0.0, clock=time.time_ns):
        from mcap.writer import Writer

        use_fast_zstd()
        unknown = [n for n in names if n not in TOPICS]
        if unknown:
            raise KeyError(f"unknown topic(s) {', '.join(unknown)}; known: {', '.join(sorted(TOPICS))}")
        if frame_format not in mcapio.FRAME_FORMATS:
            raise ValueError(f"frame format must be one of {', '.join(mcapio.FRAME_FORMATS)}, got {frame_format!r}")
        self.frame_format = frame_format
        self._thinner = Thinner(frame_hz)
        self.names = list(names)
        self.path = Path(path)
        self._clock = clock
        self._f = open(self.path, "wb")
        self.writer = Writer(self._f)
        self.writer.start(profile="", library="softstewart")
        self.channels: dict[str, int] = {}
        for n in self.names:
            sname, sdata = mcapio.schema(n, frame_format)
            sid = self.writer.register_schema(sname, "jsonschema", sdata)
            self.channels[n] = self.writer.register_channel(topic(n).key(rig), mcapio.ENCODING, sid, {"topic": n})
        self.counts = {n: 0 for n in self.names}
        self.dropped = {n: 0 for n in self.names}  # undecodable, or the queue was full
        self._gaps = {n: SeqGaps() for n in self.names if n in ONE_PUBLISHER}
        self._skipped = {n: 0 for n in self.names}  # arrived but not queued (thinned, queue full) since the last
        self.last_error = ""
        self._q: queue.Queue = queue.Queue()
        self._queued = 0  # payload bytes in the queue
        self._qlock = threading.Lock()
        self._decoders = {n: msgspec.msgpack.Decoder(topic(n).type) for n in self.names}
        self._drain_until: float | None = None  # set at close: monotonic time past which the queue is dropped
        self._thread = threading.Thread(target=self._write_loop, name="mcap-writer", daemon=True)
        self._thread.start()
        self._subs = [session.declare_subscriber(topic(n).key(rig), self._handler(n)) for n in self.names]

    def _handler(self, name: str):
        def handle(sample) -> None:
            t_ns = self._clock()
            if name == "frame" and not self._thinner.keep(t_ns):
                self._skipped[name] += 1
                return
            raw = sample.payload.to_bytes()
            with self._qlock:
                if self._queued + len(raw) > QUEUE_BYTES:
                    self.dropped[name] += 1
                    self._skipped[name] += 1
                    return
                self._queued += len(raw)
                skipped, self._skipped[name] = self._skipped[name], 0
            self._q.put((name, t_ns, raw, skipped))

        return handle

    def _write_loop(self) -> None:
        undecoded = {n: 0 for n in self.names}  # arrived but unreadable since the last written: not lost
        while True:
            item = self._q.get()
            if item is None:
                return
            name, t_ns, raw, skipped = item
            with self._qlock:
                self._queued -= len(raw)
            if self._drain_until is not None and time.monotonic() > self._drain_until:
                self.dropped[name] += 1  # stopping, and out of time for the rest of the queue
                self.last_error = f"stopped with messages still queued (more than {DRAIN_S:g} s of writing)"
                continue
            try:
                msg = self._decoders[name].decode(raw)
                data = mcapio.encode(name, msg, self.frame_format)
            except (msgspec.DecodeError, ValueError, TypeError) as e:
                self.dropped[name] += 1
                self.last_error = f"{name}: {e}"
                undecoded[name] += 1 + skipped
                continue
            if name in self._gaps:  # the seq is read here, off the bus's thread, from the message decoded anyway
                self._gaps[name].see(msg.seq, skipped + undecoded[name])
                undecoded[name] = 0
            self.writer.add_message(self.channels[name], log_time=t_ns, data=data,
                                    publish_time=msg.stamp_ns or t_ns, sequence=msg.seq & 0xFFFFFFFF)
            self.counts[name] += 1

    @property
    def lost(self) -> dict[str, int]:
        """Per topic with one publisher, the messages that never reached the recorder (seq gaps)."""
        return {n: g.lost for n, g in self._gaps.items()}

    @property
    def thinned(self) -> int:
        """Camera frames left out to keep ``frame_hz``."""
        return self._thinner.thinned

    def close(self, drain_s: float = DRAIN_S) -> dict[str, int]:
        """Stop listening, write what is queued (for at most ``drain_s``; the rest is counted as dropped),
        finish the file; the per-topic counts written."""
        for sub in self._subs:
            try:
                sub.undeclare()
            except Exception:
                pass
        self._drain_until = time.monotonic() + drain_s
        self._q.put(None)
        self._thread.join()
        self.writer.finish()
        self._f.close()
        return dict(self.counts)


def read_messages(path: Path, names: list[str] | None = None):
    """(topic name, log time ns, message) of a recording, in log-time order; only ``names`` if given."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        reader = make_reader(f)
        for _schema, channel, message in reader.iter_messages(log_time_order=True):
            name = channel.metadata.get("topic", "")
            if name not in TOPICS or (names is not None and name not in names):
                continue
            yield name, message.log_time, mcapio.decode(name, message.data)


def replay(session, rig: str, path: Path, names: list[str] | None = None, speed: float = 1.0,
           shift: bool = True, stop: threading.Event | None = None, on_start=None) -> dict[str, int]:
    """Publish a recording on the bus at its recorded pace / ``speed``; per-topic counts published."""
    from shared.bus import Publisher

    pubs: dict[str, Publisher] = {}
    counts: dict[str, int] = {}
    t0_log = t0_wall = None
    offset = 0
    try:
        for name, t_log, msg in read_messages(path, names):
            if stop is not None and stop.is_set():
                break
            now = time.monotonic()
            if t0_log is None:
                t0_log, t0_wall = t_log, now
                offset = time.time_ns() - t_log if shift else 0
                if on_start is not None:
                    on_start(offset)
            wait = (t_log - t0_log) * 1e-9 / speed - (now - t0_wall)
            if wait > 0:
                if stop is not None:
                    if stop.wait(wait):
                        break
                else:
                    time.sleep(wait)
            if name not in pubs:
                pubs[name] = Publisher(session, name, rig)
            pubs[name].put(mcapio.shift_stamps(msg, offset))
            counts[name] = counts.get(name, 0) + 1
    finally:
        for p in pubs.values():
            p.close()
    return counts
