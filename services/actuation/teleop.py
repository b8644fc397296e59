"""Keyboard teleoperation: keys or scripted lines → a roll/pitch action published at a fixed rate.

Pure parts (``Teleop.key``, ``parse_line``, ``KeyReader``) are separate from
the terminal and the bus, so they are testable. On a TTY: arrows or WASD step
the action, space levels it, q quits, and the terminal is restored on every
exit path. Without a TTY (a pipe, a script) each line ``ROLL PITCH [SECONDS]``
sets the action and holds it for SECONDS before the next line is read (without
SECONDS, until the next line arrives); ``level`` and ``q``/``quit`` work too;
end of input stops once the last action was published.
"""

from __future__ import annotations

import math
import os
import select
import sys
import time
from dataclasses import dataclass, field

STEP = 0.1  # action change per key press

KEYS = {
    "\x1b[A": (0, +1),  # up: pitch +
    "\x1b[B": (0, -1),
    "\x1b[C": (+1, 0),  # right: roll +
    "\x1b[D": (-1, 0),
    "w": (0, +1),
    "s": (0, -1),
    "d": (+1, 0),
    "a": (-1, 0),
}


@dataclass
class Teleop:
    step: float = STEP
    action: list[float] = field(default_factory=lambda: [0.0, 0.0])
    quit: bool = False

    def key(self, k: str) -> None:
        if k in ("q", "Q", "\x03", "\x04"):  # q, Ctrl-C, Ctrl-D (raw mode delivers them as bytes)
            self.quit = True
        elif k == " ":
            self.action = [0.0, 0.0]
        elif k.lower() in KEYS or k in KEYS:
            dr, dp = KEYS.get(k, KEYS.get(k.lower(), (0, 0)))
            self.action = [_clip(self.action[0] + dr * self.step), _clip(self.action[1] + dp * self.step)]


def _clip(x: float) -> float:
    return round(max(-1.0, min(1.0, x)), 6)


class LineError(ValueError):
    pass


def parse_line(line: str) -> tuple[str, tuple[float, float], float | None]:
    """``"0.2 -0.1"`` → ("set", (0.2, -0.1), None); ``"0.2 0 1.5"`` holds 1.5 s; ``level``; ``q``; blank/#: skip."""
    text = line.split("#", 1)[0].strip()
    if not text:
        return "skip", (0.0, 0.0), None
    low = text.lower()
    if low in ("q", "quit", "exit"):
        return "quit", (0.0, 0.0), None
    if low in ("level", "space", "0"):
        return "set", (0.0, 0.0), None
    parts = text.replace(",", " ").split()
    if len(parts) not in (2, 3):
        raise LineError(f"expected 'ROLL PITCH [SECONDS]', got {line.strip()!r}")
    try:
        values = [float(p) for p in parts]
    except ValueError:
        raise LineError(f"not numbers: {line.strip()!r}") from None
    if not all(math.isfinite(v) for v in values):
        raise LineError(f"not finite: {line.strip()!r}")
    hold = values[2] if len(parts) == 3 else None
    if hold is not None and hold < 0:
        raise LineError(f"negative duration: {line.strip()!r}")
    return "set", (values[0], values[1]), hold


class KeyReader:
    """Splits raw terminal bytes into keys, keeping arrow escape sequences whole."""

    def __init__(self) -> None:
        self.buf = ""

    def feed(self, text: str) -> list[str]:
        self.buf += text
        keys = []
        while self.buf:
            if self.buf.startswith("\x1b"):
                if len(self.buf) < 3:
                    break  # the rest of the sequence is on its way
                keys.append(self.buf[:3])
                self.buf = self.buf[3:]
            else:
                keys.append(self.buf[0])
                self.buf = self.buf[1:]
        return keys


def run(publish, rate_hz: float, stop, stdin=None, out=sys.stderr) -> int:
    """Publish ``publish((roll, pitch))`` at ``rate_hz`` until q, end of input, or ``stop`` is set."""
    stdin = stdin or sys.stdin
    period = 1.0 / rate_hz
    if stdin.isatty():
        return _run_tty(publish, period, stop, stdin, out)
    return _run_lines(publish, period, stop, stdin, out)


def _run_tty(publish, period, stop, stdin, out) -> int:
    import termios
    import tty

    fd = stdin.fileno()
    saved = termios.tcgetattr(fd)
    t = Teleop()
    reader = KeyReader()
    out.write("teleop: arrows/WASD tilt, space levels, q quits\r\n")
    try:
        tty.setraw(fd)
        next_t = time.monotonic()
        while not stop.is_set() and not t.quit:
            wait = max(0.0, next_t - time.monotonic())
            ready, _, _ = select.select([fd], [], [], wait)
            if ready:
                for k in reader.feed(os.read(fd, 64).decode(errors="replace")):
                    t.key(k)
                out.write(f"\rroll {t.action[0]:+.2f}  pitch {t.action[1]:+.2f}   ")
                out.flush()
            if time.monotonic() >= next_t:
                publish(tuple(t.action))
                next_t += period
    finally:
        termios.tcsetattr(fd, termios.TCSADRAIN, saved)
        publish((0.0, 0.0))  # leave the plate commanded level
        out.write("\n")
    return 0


def _run_lines(publish, period, stop, stdin, out) -> int:
    import queue
    import threading

    lines: queue.Queue[str | None] = queue.Queue()

    def reader() -> None:  # a blocking readline is fine on its own daemon thread
        try:
            for line in stdin:
                lines.put(line)
        finally:
            lines.put(None)

    threading.Thread(target=reader, name="teleop-stdin", daemon=True).start()
    action = (0.0, 0.0)
    hold_until = 0.0
    eof = False
    published = False
    next_t = time.monotonic()
    while not stop.is_set():
        now = time.monotonic()
        while not eof and now >= hold_until:
            try:
                line = lines.get_nowait()
            except queue.Empty:
                break
            if line is None:
                eof = True
                break
            try:
                kind, value, hold = parse_line(line)
            except LineError as e:
                out.write(f"teleop: {e}\n")
                continue
            if kind == "quit":
                return 0
            if kind == "set":
                action, published = value, False
                hold_until = now + hold if hold else now
        if eof and now >= hold_until and published:
            return 0
        if now >= next_t:
            publish(action)
            published = True
            next_t = max(next_t + period, now)
        stop.wait(max(0.0, next_t - time.monotonic()))
    return 0
