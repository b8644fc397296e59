"""Clocks: wall time on hardware; the sim's published clock in simulation (like use_sim_time)."""

from __future__ import annotations

import threading
import time


def wall_ns() -> int:
    return time.time_ns()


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
