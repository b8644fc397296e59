"""The dashboard's bus side as pure bookkeeping: what the page shows, built from messages.

``Board`` takes messages (``on_<topic>``) and answers ``snapshot()``; it keeps only
latest values, bounded histories and counters, so feeding it a message costs a few
dict writes on zenoh's thread. It knows nothing of zenoh or the web.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque

from shared import schemas as s

# events worth a mark on the error plot (setpoint changes are far too many to mark)
MARKED_EVENTS = ("start", "pause", "resume", "stop", "train_end", "eval_start", "eval_end", "fault",
                 "service_lost", "service_back")
PATH_KEPT = 180  # puck positions in the drawn path (3 s of valid states at 60 Hz)
SERIES_KEPT = 50_000  # points of the error/reward series a page can get at once (one per control step)
MARKS_KEPT = 500
ALERTS_KEPT = 20


class FrameThrottle:
    """The camera view's share of the rig host: its frame rate scaled down while the control loop misses deadlines.

    Fed the learner's cumulative (step, deadline misses): over each ``window_steps`` control steps, more
    than ``max_miss_frac`` of them missed halves the scale (down to ``min_scale``), and ``quiet_windows``
    windows in a row without a miss double it back (up to 1). On a two-core rig host the page's frames
    (scaled and JPEG-encoded here, decoded and drawn by the browser) are the part of the page that costs,
    and the loop's deadlines come first; the plots and panels are not thinned.
    """

    def __init__(self, window_steps: int = 50, max_miss_frac: float = 0.02, min_scale: float = 0.125,
                 quiet_windows: int = 3):
        self.window_steps, self.max_miss_frac = window_steps, max_miss_frac
        self.min_scale, self.quiet_windows = min_scale, quiet_windows
        self.scale = 1.0
        self._start: tuple[int, int] | None = None  # (step, misses) at the window's start
        self._quiet = 0

    def update(self, step: int, misses: int) -> float:
        """The scale after the learner's latest (step, misses); a step or count going back (a new run,
        a restarted learner) starts a fresh window."""
        if self._start is None or step < self._start[0] or misses < self._start[1]:
            self._start = (step, misses)
            return self.scale
        steps, missed = step - self._start[0], misses - self._start[1]
        if missed > self.max_miss_frac * self.window_steps:  # no need to wait for the window's end
            self.scale = max(self.min_scale, self.scale / 2)
            self._quiet = 0
            self._start = (step, misses)
        elif steps >= self.window_steps:
            self._quiet = self._quiet + 1 if missed == 0 else 0
            if self._quiet >= self.quiet_windows and self.scale < 1.0:
                self.scale = min(1.0, self.scale * 2)
                self._quiet = 0
            self._start = (step, misses)
        return self.scale


class Board:
    """The live picture of one rig: latest messages, the puck's path, the per-step error and reward series."""

    def __init__(self, clock=time.monotonic):
        self._lock = threading.Lock()
        self._clock = clock
        self.state: s.State | None = None
        self.setpoint: s.Setpoint | None = None
        self.schedule: s.Schedule | None = None
        self.telemetry: s.ServoTelemetry | None = None
        self.stats: s.LearnerStats | None = None
        self.path: deque[tuple[float, float]] = deque(maxlen=PATH_KEPT)
        self.alerts: deque[dict] = deque(maxlen=ALERTS_KEPT)
        self.run_id = ""
        self.epoch = 0  # bumped when a new run starts: pages drop their series
        self.series: list[tuple[int, float | None, float | None]] = []  # (step, error cm, reward)
        self.series_base = 0  # global index of series[0] (older points were dropped)
        self.marks: list[dict] = []
        self.marks_total = 0  # marks made in this run (the list keeps the newest MARKS_KEPT)
        self._bin_step: int | None = None
        self._bin_err = 0.0
        self._bin_n = 0
        self.counts: dict[str, int] = {}
        self.throttle = FrameThrottle()

    # -- messages (zenoh's threads) ------------------------------------------------------------
    def _count(self, name: str) -> None:
        self.counts[name] = self.counts.get(name, 0) + 1

    def on_state(self, m: s.State) -> None:
        with self._lock:
            self._count("state")
            self.state = m
            if not m.puck_valid:
                return
            self.path.append((round(m.puck_xy_m[0], 5), round(m.puck_xy_m[1], 5)))
            sp, sch = self.setpoint, self.schedule
            if sp is None or sch is None or sch.phase not in ("train", "eval"):
                return
            err_cm = 100.0 * math.hypot(m.puck_xy_m[0] - sp.xy_m[0], m.puck_xy_m[1] - sp.xy_m[1])
            if self._bin_step != sch.step:
                self._close_bin()
                self._bin_step = sch.step
            self._bin_err += err_cm
            self._bin_n += 1

    def _close_bin(self) -> None:
        if self._bin_step is None or self._bin_n == 0:
            return
        reward = self.stats.reward if self.stats is not None else None
        self.series.append((self._bin_step, round(self._bin_err / self._bin_n, 3), reward))
        self._bin_err, self._bin_n = 0.0, 0
        if len(self.series) > SERIES_KEPT:
            drop = len(self.series) - SERIES_KEPT // 2
            del self.series[:drop]
            self.series_base += drop

    def on_setpoint(self, m: s.Setpoint) -> None:
        with self._lock:
            self._count("setpoint")
            self.setpoint = m

    def on_schedule(self, m: s.Schedule) -> None:
        with self._lock:
            self._count("schedule")
            if m.run_id and m.run_id != self.run_id:
                self._new_run(m.run_id)
            self.schedule = m

    def _new_run(self, run_id: str) -> None:
        self.run_id = run_id
        self.epoch += 1
        self.series_base += len(self.series)
        self.series = []
        self.marks = []
        self.marks_total = 0
        self._bin_step, self._bin_err, self._bin_n = None, 0.0, 0

    def on_telemetry(self, m: s.ServoTelemetry) -> None:
        with self._lock:
            self._count("telemetry")
            self.telemetry = m

    def on_learner_stats(self, m: s.LearnerStats) -> None:
        with self._lock:
            self._count("learner_stats")
            self.stats = m
            self.throttle.update(m.step, m.deadline_misses)

    def on_run_event(self, m: s.RunEvent) -> None:
        with self._lock:
            self._count("run_event")
            if m.run_id and m.run_id != self.run_id and m.kind == "start":
                self._new_run(m.run_id)
            if m.kind in MARKED_EVENTS:
                self.marks.append({"step": m.step, "kind": m.kind, "detail": m.detail})
                self.marks_total += 1
                del self.marks[:-MARKS_KEPT]

    def on_alert(self, m: s.Alert) -> None:
        with self._lock:
            self._count("alert")
            self.alerts.append({"source": m.source, "level": m.level, "message": m.message})

    def on_command(self, m: s.Command) -> None:
        with self._lock:
            self._count("command")

    def on_clock(self, m: s.Clock) -> None:
        with self._lock:
            self._count("clock")

    # -- the page's view ------------------------------------------------------------------------
    def snapshot(self, since: int, epoch: int, marks_n: int) -> dict:
        """Everything the page draws: series points from global index ``since`` on, the marks when more
        than the ``marks_n`` the page has were made (everything again if ``epoch``, the run, changed)."""
        with self._lock:
            if epoch != self.epoch:
                since, marks_n = self.series_base, -1
            start = max(0, since - self.series_base)
            pts = self.series[start:]
            st, sp, sch, tel, ls = self.state, self.setpoint, self.schedule, self.telemetry, self.stats
            out = {
                "type": "snapshot",
                "epoch": self.epoch,
                "run_id": self.run_id,
                "series_from": self.series_base + start,
                "series_next": self.series_base + len(self.series),
                "series": pts,
                "marks": list(self.marks) if marks_n != self.marks_total else None,
                "marks_total": self.marks_total,
                "path": list(self.path),
                "alerts": list(self.alerts),
                "state": s.to_dict(st) if st is not None else None,
                "setpoint": s.to_dict(sp) if sp is not None else None,
                "schedule": s.to_dict(sch) if sch is not None else None,
                "telemetry": s.to_dict(tel) if tel is not None else None,
                "learner": s.to_dict(ls) if ls is not None else None,
                "frame_scale": self.throttle.scale,
            }
        return out

    def frame_scale(self) -> float:
        """What share of its asked-for frame rate a page gets now (see ``FrameThrottle``)."""
        with self._lock:
            return self.throttle.scale

    def counts_now(self) -> dict[str, int]:
        with self._lock:
            return dict(self.counts)


class Rates:
    """Messages per second of each counter over a sliding window (for the services' health)."""

    def __init__(self, window_s: float = 2.0, clock=time.monotonic):
        self.window_s = window_s
        self._clock = clock
        self._hist: deque[tuple[float, dict[str, int]]] = deque()

    def update(self, counts: dict[str, int]) -> dict[str, float]:
        now = self._clock()
        self._hist.append((now, dict(counts)))
        while len(self._hist) > 2 and now - self._hist[1][0] >= self.window_s:
            self._hist.popleft()
        t0, c0 = self._hist[0]
        dt = now - t0
        if dt <= 0:
            return {k: 0.0 for k in counts}
        return {k: round((v - c0.get(k, 0)) / dt, 1) for k, v in counts.items()}
