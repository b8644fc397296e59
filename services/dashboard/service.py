"""The dashboard service: the run live in a browser page, and its controls (`softstewart dashboard`).

Bus side: typed subscribers feed a ``Board`` (services/dashboard/hub.py) on zenoh's
threads. The camera and detections topics are subscribed to only while a page is
open (the sim's frames are ~55 MB/s that the router would otherwise copy to this
process for nothing), and a frame's payload is kept as zenoh delivered it, uncopied, until one
is picked for a page. A helper thread polls liveliness and the topic rates once a second.

Web side (aiohttp, one process, no CDN: the page is static/index.html with
hand-written canvas drawing): ``/`` serves the page, ``/ws`` is one websocket per
page that receives the newest frame as a JPEG at the rate the page asks for (at
most ``fps``; each frame is scaled down and encoded once for all pages, off the
event loop, and only when a page is due one) and a JSON snapshot at most
``SNAPSHOT_HZ``, and sends run controls. Controls go to the supervisor's queryable with the CLI's checks
(services/supervisor/controls.py), so the page can do nothing the CLI cannot.
It binds to 127.0.0.1 unless told otherwise; with ``token`` set, the page and the
websocket need ``?token=...``.
"""

from __future__ import annotations

import asyncio
import json
import logging
import struct
import threading
import time
from collections import deque
from pathlib import Path

import msgspec

from services.dashboard.hub import Board, Rates
from shared import schemas as s
from shared.topics import SERVICE_TOPICS, query_key, topic

log = logging.getLogger("softstewart.dashboard")

STATIC = Path(__file__).parent / "static"
DETECTIONS_KEPT = 90  # recent detections, to pair with the frame they came from (1.5 s at 60 Hz)
FRAMES_KEPT = 8  # recent raw frames: the page gets the newest one perception has reported on
FRAME_POLL_S = 0.01  # a page due a frame looks for a new one this often (the sim renders one per 17 ms)
SNAPSHOT_HZ = 10.0  # the plate view's redraws; the plot and panels need far fewer
FED_TOPICS = ("state", "setpoint", "schedule", "telemetry", "learner_stats", "run_event", "alert", "command",
              "clock")


class Dashboard:
    """The bus side: subscriptions, the board, frames for the page, requests to the supervisor."""

    def __init__(self, cfg, session, frame_width: int = 640, jpeg_quality: int = 70):
        from shared.bus import Subscriber

        self.cfg = cfg
        self.session = session
        self.rig = cfg.bus.rig
        self.frame_width = frame_width
        self.jpeg_quality = jpeg_quality
        self.board = Board()
        self.subs = [Subscriber(session, name, self.rig, on_msg=getattr(self.board, f"on_{name}"))
                     for name in FED_TOPICS]
        self._det_lock = threading.Lock()
        self._dets: deque[s.Detections] = deque(maxlen=DETECTIONS_KEPT)
        self._det_t = -1e9  # when the last detections came
        self._det_sub = None  # detections, like frames, only while a page is open
        self.viewers = 0  # open pages; the camera topic is subscribed to only while there is one
        self._frame_lock = threading.Lock()
        self._frames: deque[tuple[int, object]] = deque(maxlen=FRAMES_KEPT)  # (frame number, zenoh payload)
        self._frame_n = 0
        self.frames_in = 0
        self.frames_encoded = 0
        self._frame_dec = msgspec.msgpack.Decoder(s.Frame)
        self._frame_sub = None
        self._encode_lock = threading.Lock()
        self._jpeg: tuple[int, bytes] | None = None  # (frame number, header + JPEG)
        self.health: dict = {}
        self._stop = threading.Event()
        self._rates = Rates()
        self._health_thread = threading.Thread(target=self._health_loop, name="health", daemon=True)
        self._health_thread.start()

    # -- zenoh's threads -----------------------------------------------------------------------
    def _on_detections(self, d: s.Detections) -> None:
        with self._det_lock:
            self._dets.append(d)
            self._det_t = time.monotonic()

    def _on_frame(self, sample) -> None:
        with self._frame_lock:
            self._frame_n += 1
            self._frames.append((self._frame_n, sample.payload))
            self.frames_in += 1

    # -- pages come and go (the event loop) ----------------------------------------------------
    def attach(self) -> None:
        """A page opened: the first one subscribes to the camera."""
        from shared.bus import Subscriber

        self.viewers += 1
        if self._frame_sub is None:
            self._det_sub = Subscriber(self.session, "detections", self.rig, on_msg=self._on_detections)
            self._frame_sub = self.session.declare_subscriber(topic("frame").key(self.rig), self._on_frame)
            log.info("a page is open: receiving camera frames")

    def detach(self) -> None:
        """A page closed: the last one unsubscribes, and the kept frames go."""
        self.viewers -= 1
        if self.viewers <= 0 and self._frame_sub is not None:
            self._drop_camera()
            log.info("no page is open: camera frames no longer received")

    def _drop_camera(self) -> None:
        sub, self._frame_sub = self._frame_sub, None
        det, self._det_sub = self._det_sub, None
        try:
            sub.undeclare()
        except Exception as e:  # the session is closing
            log.debug("undeclaring the frame subscriber: %s", e)
        if det is not None:
            det.close()
        with self._frame_lock:
            self._frames.clear()
        with self._det_lock:
            self._dets.clear()

    # -- the health thread ---------------------------------------------------------------------
    def _health_loop(self) -> None:
        from shared.bus import alive_services

        while not self._stop.is_set():
            try:
                alive = alive_services(self.session, self.rig, timeout_s=0.8)
            except Exception as e:  # the session closed under us, or the router went away
                log.debug("liveliness query failed: %s", e)
                alive = set()
            rates = self._rates.update(self.board.counts_now())
            names = sorted(set(SERVICE_TOPICS) | (alive - {"dashboard"}))
            self.health = {
                n: {"alive": n in alive, "topic": SERVICE_TOPICS.get(n),
                    "rate_hz": rates.get(SERVICE_TOPICS.get(n, ""), 0.0)}
                for n in names
            }
            self._stop.wait(1.0)

    # -- what the page gets --------------------------------------------------------------------
    def hello(self) -> dict:
        g = self.cfg.geometry
        from shared.config import ALGOS
        from shared.schemas import OPERATOR_FAULTS

        return {"type": "hello", "rig": self.rig, "plate_side_m": g.plate_side_m, "puck_radius_m": g.puck_radius_m,
                "algos": list(ALGOS), "faults": list(OPERATOR_FAULTS)}

    def snapshot(self, since: int, epoch: int, marks_n: int) -> dict:
        snap = self.board.snapshot(since, epoch, marks_n)
        snap["health"] = self.health
        snap["t"] = time.time()
        return snap

    def frame_number(self) -> int:
        with self._frame_lock:
            return self._frame_n

    def _pick_frame(self):
        """(number, frame, detections) of the newest kept frame perception has reported on, else the newest."""
        with self._frame_lock:
            kept = list(self._frames)
        with self._det_lock:
            dets = {d.capture_stamp_ns: d for d in self._dets}
            reporting = time.monotonic() - self._det_t < 0.5
        newest = None
        for n, payload in reversed(kept):
            if self._jpeg is not None and n <= self._jpeg[0]:
                break  # nothing newer than what was sent has a report
            try:
                f = self._frame_dec.decode(payload.to_bytes())
            except (msgspec.DecodeError, ValueError):
                continue
            if f.capture_stamp_ns in dets:
                return n, f, dets[f.capture_stamp_ns]
            if newest is None:
                newest = (n, f, None)
        if newest is not None and not reporting:  # perception is not reporting: the camera as it is
            return newest
        return None

    def encoded_frame(self) -> tuple[int, bytes] | None:
        """The frame to show as (number, message): 4-byte header length, JSON header, JPEG (encoded once)."""
        with self._encode_lock:  # two pages due at once: the second gets the first one's encoding
            return self._encode_newest()

    def _encode_newest(self) -> tuple[int, bytes] | None:
        import cv2
        import numpy as np

        if self._jpeg is not None and self._jpeg[0] == self.frame_number():
            return self._jpeg
        picked = self._pick_frame()
        if picked is None:
            return self._jpeg
        n, f, d = picked
        img = np.frombuffer(f.data, np.uint8)
        if img.size != f.width * f.height:
            return None
        img = img.reshape(f.height, f.width)
        if f.width > self.frame_width:
            h = max(1, round(f.height * self.frame_width / f.width))
            img = cv2.resize(img, (self.frame_width, h), interpolation=cv2.INTER_AREA)
        ok, jpg = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
        if not ok:
            return None
        det = s.to_dict(d) if d is not None else None
        head = json.dumps({"stamp": f.capture_stamp_ns, "src_w": f.width, "src_h": f.height,
                           "w": img.shape[1], "h": img.shape[0], "det": det}).encode()
        self._jpeg = (n, struct.pack(">I", len(head)) + head + jpg.tobytes())
        self.frames_encoded += 1
        return self._jpeg

    def control(self, msg: dict) -> dict:
        """A control from the page → the supervisor's reply (``ok`` False with the reason on refusal)."""
        from services.supervisor import controls as c
        from shared.bus import BusError, request

        op = msg.get("op")
        try:
            if op == "start":
                req = c.start_request(algo=msg.get("algo") or None, task=msg.get("task") or None)
            elif op == "fault":
                req = c.fault_request(str(msg.get("kind")))
            else:
                req = c.run_request(str(op))
        except c.ControlError as e:
            return {"ok": False, "error": str(e)}
        try:
            rep = request(self.session, query_key(self.rig), req, timeout_s=10.0 if op == "start" else 3.0)
        except BusError as e:
            return {"ok": False, "error": f"no supervisor answered on rig {self.rig!r}: {e}"}
        log.info("control %s → %s", op, "ok" if rep.get("ok") else rep.get("error"))
        return rep

    def close(self) -> None:
        self._stop.set()
        self._health_thread.join(timeout=3.0)
        for sub in self.subs:
            sub.close()
        if self._frame_sub is not None:
            self._drop_camera()


def make_app(dash: Dashboard, fps: float = 15.0, token: str = ""):
    """The aiohttp application: the page, its static files and the websocket."""
    from aiohttp import WSMsgType, web

    min_period = 1.0 / fps

    def allowed(request) -> bool:
        return not token or request.query.get("token") == token

    async def index(request):
        if not allowed(request):
            raise web.HTTPForbidden(text="this dashboard needs ?token=... (see `softstewart dashboard --help`)")
        return web.FileResponse(STATIC / "index.html", headers={"Cache-Control": "no-store"})

    async def ws_handler(request):
        if not allowed(request):
            raise web.HTTPForbidden(text="bad or missing token")
        ws = web.WebSocketResponse(heartbeat=30.0, max_msg_size=1 << 16)
        await ws.prepare(request)
        loop = asyncio.get_running_loop()
        dash.attach()
        cursor = {"since": 0, "epoch": -1, "marks": -1}
        rate = {"period": min_period}  # the page says how many frames a second it wants (``rate``)

        async def sender():
            await ws.send_str(json.dumps(dash.hello()))
            sent_frame = seen_frame = -1
            next_frame = next_snap = 0.0
            while not ws.closed:
                now = loop.time()
                if now >= next_frame and dash.frame_number() != seen_frame:
                    seen_frame = dash.frame_number()
                    fr = await loop.run_in_executor(None, dash.encoded_frame)
                    if fr is not None and fr[0] != sent_frame:
                        sent_frame = fr[0]
                        # fewer frames while the control loop misses its deadlines (FrameThrottle)
                        next_frame = now + rate["period"] / dash.board.frame_scale()
                        await ws.send_bytes(fr[1])
                if now >= next_snap:
                    next_snap = now + 1.0 / SNAPSHOT_HZ
                    snap = dash.snapshot(cursor["since"], cursor["epoch"], cursor["marks"])
                    cursor["since"], cursor["epoch"] = snap["series_next"], snap["epoch"]
                    cursor["marks"] = snap["marks_total"]
                    await ws.send_str(json.dumps(snap))
                # wake when the next frame or snapshot is due; while a frame is due, look again in 10 ms
                wake = max(min(next_frame, next_snap), now + FRAME_POLL_S)
                await asyncio.sleep(max(0.0, wake - loop.time()))

        task = asyncio.ensure_future(sender())
        try:
            async for msg in ws:
                if msg.type != WSMsgType.TEXT:
                    continue
                try:
                    req = json.loads(msg.data)
                except json.JSONDecodeError:
                    await ws.send_str(json.dumps({"type": "reply", "ok": False, "error": "not JSON"}))
                    continue
                if isinstance(req, dict) and req.get("type") == "rate":
                    try:
                        asked = float(req.get("fps"))
                    except (TypeError, ValueError):
                        asked = 0.0
                    if asked > 0:  # at most the server's --fps
                        rate["period"] = max(min_period, 1.0 / asked)
                    continue
                if not isinstance(req, dict) or req.get("type") != "control":
                    continue
                rep = await loop.run_in_executor(None, dash.control, req)
                await ws.send_str(json.dumps({"type": "reply", "op": req.get("op"), **rep}))
        finally:
            task.cancel()
            dash.detach()
            try:
                await task
            except (asyncio.CancelledError, ConnectionResetError, RuntimeError):
                pass
        return ws

    app = web.Application()
    app.router.add_get("/", index)
    app.router.add_get("/ws", ws_handler)
    app.router.add_static("/static/", STATIC)
    return app


def serve(dash: Dashboard, host: str, port: int, fps: float, token: str, stop: threading.Event,
          on_ready=None) -> None:
    """Serve the page until ``stop`` is set."""
    from aiohttp import web

    async def main():
        runner = web.AppRunner(make_app(dash, fps, token), handle_signals=False)
        await runner.setup()
        site = web.TCPSite(runner, host, port)
        await site.start()
        if on_ready is not None:
            on_ready(site)
        try:
            while not stop.is_set():
                await asyncio.sleep(0.2)
        finally:
            await runner.cleanup()

    asyncio.run(main())
