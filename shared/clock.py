"""Clocks: wall time on hardware; the sim's published clock in simulation (like use_sim_time)."""

from __future__ import annotations

import threading
import time


def wall_ns() -> int:
    return time.time_ns()


def wait_until(pred, timeout_s: float, poll_s: float = 0.01):
    """The first truthy value of ``pred()``, asked every ``poll_s`` for up to ``timeout_s`` (wall time); else None."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        v = pred()
        if v:
            return v
        time.sleep(poll_s)
    return None


class SimClock:
    """Follows the simulator's clock topic; falls back to wall time until the first tick.

    ``sleep_until(t_ns)`` waits for sim time to reach ``t_ns`` with a wall-clock cap,
    so a service never hangs when the sim stops publishing.
    """

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._sim_ns: int | None = None

    def on_tick(self, sim_time_ns: int) -> None:
        with self._cond:
            self._sim_ns = sim_time_ns
            self._cond.notify_all()

    def now_ns(self) -> int:
        with self._cond:
            return self._sim_ns if self._sim_ns is not None else time.time_ns()

    @property
    def following(self) -> bool:
        return self._sim_ns is not None

    def sleep_until(self, t_ns: int, max_wall_s: float = 1.0) -> bool:
        """True when sim time reached ``t_ns``; False on the wall-clock cap."""
        with self._cond:
            if self._sim_ns is None:
                dt = (t_ns - time.time_ns()) / 1e9
                if dt > 0:
                    self._cond.wait(timeout=min(dt, max_wall_s))
                return True
            return self._cond.wait_for(lambda: self._sim_ns >= t_ns, timeout=max_wall_s)


class RateClock:
    """A service's own monotonic clock that runs at the sim's rate, never at its value.

    Safety timers (command and state watchdogs) must count sim seconds when the
    sim runs slower or faster than real time, yet nothing on the bus may stop
    or jump them. So the sim's clock only sets a *rate*: sim seconds per wall
    second over ``window_s``, clamped to [``rate_min``, ``rate_max``]; time
    itself is integrated from ``time.monotonic``. A tick that goes back, or
    forward faster than ``rate_max`` allows (a second publisher, a spoof),
    makes the clock distrust the sim for ``distrust_s`` and run at the wall's
    rate; with no tick for ``stale_s`` it also runs at the wall's rate.
    """

    def __init__(
        self,
        wall=time.monotonic,
        rate_min: float = 0.2,
        rate_max: float = 10.0,
        window_s: float = 0.5,
        distrust_s: float = 2.0,
        stale_s: float = 1.0,
    ) -> None:
        self.wall = wall
        self.rate_min, self.rate_max = rate_min, rate_max
        self.window_s, self.distrust_s, self.stale_s = window_s, distrust_s, stale_s
        self._lock = threading.Lock()
        w = wall()
        self._t = w  # this clock's reading at wall time self._w
        self._w = w
        self.rate = 1.0
        self._ref: tuple[float, int] | None = None  # (wall, sim ns) at the start of the rate window
        self._last: tuple[float, int] | None = None
        self._distrust_until = -1.0
        self.rejected_ticks = 0

    def _advance(self, w: float) -> None:
        rate = self.rate
        if w < self._distrust_until or self._last is None or w - self._last[0] > self.stale_s:
            rate = 1.0
        self._t += max(0.0, w - self._w) * rate
        self._w = max(self._w, w)

    def on_tick(self, sim_time_ns: int) -> None:
        with self._lock:
            w = self.wall()
            self._advance(w)
            last = self._last
            if last is not None:
                d_sim = (sim_time_ns - last[1]) / 1e9
                d_wall = w - last[0]
                if d_sim < 0 or d_sim > self.rate_max * d_wall + 0.05:
                    self.rejected_ticks += 1
                    self._distrust_until = w + self.distrust_s
                    self.rate = 1.0
                    self._ref = self._last = (w, sim_time_ns)
                    return
            self._last = (w, sim_time_ns)
            if self._ref is None:
                self._ref = self._last
                return
            span = w - self._ref[0]
            if span >= self.window_s:
                r = (sim_time_ns - self._ref[1]) / 1e9 / span
                self.rate = min(self.rate_max, max(self.rate_min, r))
                self._ref = self._last

    def __call__(self) -> float:
        """Seconds on this clock (monotonic, from the wall's origin)."""
        with self._lock:
            self._advance(self.wall())
            return self._t
