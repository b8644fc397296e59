"""The perception service: camera → Estimator → ``state`` topic, at the camera's frame rate.

Thin wiring only: open the source, build the pipeline from config, and loop on
the service's own thread, always taking the newest frame (older ones are
skipped, never queued). Declares liveliness ``perception`` and reports its
rate, drops and timing on stderr every few seconds.
"""

from __future__ import annotations

import sys
import threading
import time

import numpy as np

from services.perception.calibration import Intrinsics
from services.perception.camera import Camera
from services.perception.estimator import Estimator
from shared.config import Config


class PerceptionService:
    def __init__(self, cfg: Config, camera: Camera, intr: Intrinsics, session, rig: str):
        from shared.bus import Publisher, declare_alive

        self.cfg = cfg
        self.camera = camera
        self.estimator = Estimator(cfg, intr.K, intr.dist)
        self.pub = Publisher(session, "state", rig)
        self.token = declare_alive(session, rig, "perception")
        self.published = 0

    def step(self, timeout_s: float = 0.5) -> bool:
        """Process the newest frame if one comes within ``timeout_s``; False if none came."""
        f = self.camera.read(timeout_s)
        if f is None:
            return False
        self.pub.put(self.estimator.process(f.image, f.capture_stamp_ns))
        self.published += 1
        return True

    def report(self, dt_s: float, n: int) -> str:
        st = self.estimator.stats
        ms = np.array(st.process_ms[-max(n, 1) :]) if st.process_ms else np.zeros(1)
        bad = self.camera.bad + getattr(self.camera, "undecodable", 0)
        why = f" (last: {self.camera.last_error})" if self.camera.bad and self.camera.last_error else ""
        return (
            f"perception: {n / dt_s:.1f} states/s, process p50 {np.percentile(ms, 50):.1f} ms "
            f"p99 {np.percentile(ms, 99):.1f} ms, plate valid {st.plate_valid}/{st.frames}, "
            f"puck valid {st.puck_valid}/{st.frames}, skipped {self.camera.skipped}, bad frames {bad}{why}"
        )

    def run(self, stop: threading.Event, seconds: float = 0.0, report_every_s: float = 5.0) -> None:
        t0 = t_rep = time.monotonic()
        n_rep = 0
        while not stop.is_set():
            if self.step(0.5):
                n_rep += 1
            now = time.monotonic()
            if now - t_rep >= report_every_s:
                print(self.report(now - t_rep, n_rep), file=sys.stderr, flush=True)
                t_rep, n_rep = now, 0
            if seconds and now - t0 >= seconds:
                break

    def close(self) -> None:
        for f in (self.pub.close, self.token.undeclare, self.camera.close, self.estimator.close):
            try:
                f()
            except Exception:
                pass
