"""`softstewart perception` as a process: rendered frames in over a real router, State out at 60 Hz."""

from __future__ import annotations

import re
import threading
import time

import numpy as np
import pytest

from tests.procs import run_cli as cli

DEG = np.pi / 180
FPS = 60.0


class FramePublisher(threading.Thread):
    """Publishes pre-rendered frames at 60 Hz (a ping-pong trajectory, so the puck never jumps)."""

    def __init__(self, endpoint: str, n: int = 60):
        super().__init__(daemon=True)
        from services.sim.render import Renderer
        from shared.config import load_config

        cfg = load_config()
        r = Renderer(cfg, seed=11)
        self.truth = []
        self.frames = []
        for i in range(n):
            s = i / (n - 1)
            rpy = (6 * DEG * np.sin(2 * np.pi * s), -5 * DEG * np.cos(2 * np.pi * s), 0.5 * DEG * s)
            xy = (-0.12 + 0.24 * s, 0.1 - 0.15 * s)
            self.truth.append((np.array(rpy), np.array(xy)))
            self.frames.append(r.render(rpy, xy).tobytes())
        self.order = list(range(n)) + list(range(n - 2, 0, -1))
        self.w, self.h = cfg.camera.width, cfg.camera.height
        self.endpoint = endpoint
        self.stop = threading.Event()
        self.sent: dict[int, int] = {}  # capture stamp → truth index
        self.error: BaseException | None = None

    def run(self) -> None:
        from shared.bus import Publisher, open_session
        from shared.schemas import Frame

        try:
            with open_session(connect=[self.endpoint]) as session:
                pub = Publisher(session, "frame", "sim")
                t_next, k = time.monotonic(), 0
                while not self.stop.is_set():
                    i = self.order[k % len(self.order)]
                    stamp = time.time_ns()
                    self.sent[stamp] = i
                    pub.put(Frame(capture_stamp_ns=stamp, width=self.w, height=self.h, data=self.frames[i]))
                    k += 1
                    t_next += 1 / FPS
                    self.stop.wait(max(0.0, t_next - time.monotonic()))
                pub.close()
        except BaseException as e:  # reported by the test
            self.error = e


def test_states_at_frame_rate_with_accurate_values_and_garbage_is_dropped(router, procs):
    from shared.bus import Subscriber, alive_services, open_session
    from shared.schemas import Command, Frame
    from shared.topics import topic

    pub = FramePublisher(router)
    perc = procs.start(
        "perception", "--connect", router, "--source", "zenoh", "--report-s", "1", name="perception"
    )
    states = []
    lock = threading.Lock()

    def keep(m):
        with lock:
            states.append((time.monotonic(), m))

    with open_session(connect=[router]) as session:
        sub = Subscriber(session, "state", "sim", on_msg=keep)
        pub.start()
        try:
            deadline = time.monotonic() + 30
            while time.monotonic() < deadline and sub.received < 30:
                assert perc.alive(), perc.output()
                time.sleep(0.1)
            assert sub.received >= 30, f"no states\n{perc.output()}"
            assert "perception" in alive_services(session, "sim")
            t0 = time.monotonic()
            time.sleep(3.0)
            with lock:
                window = [m for t, m in states if t >= t0]
            rate = len(window) / 3.0
            assert rate >= 55, f"{rate:.1f} states/s\n{perc.output()}"

            # values against the truth of the frame each state came from
            tilt_err, puck_err = [], []
            for m in window:
                assert m.plate_valid and m.puck_valid, m
                rpy, xy = pub.truth[pub.sent[m.capture_stamp_ns]]
                tilt_err.append(np.degrees(np.abs(np.array(m.plate_rpy_rad) - rpy)))
                puck_err.append(np.hypot(*(np.array(m.puck_xy_m) - xy)))
            assert np.mean(tilt_err) < 0.5 and np.mean(puck_err) < 0.003
            seqs = [m.seq for m in window]
            assert seqs == sorted(seqs) and all(m.stamp_ns >= m.capture_stamp_ns for m in window)

            # garbage, another message type and a malformed frame on the frame topic
            key = topic("frame").key("sim")
            from shared.bus import encode

            for payload in (
                b"\x00garbage\xff",
                encode(Command(action=(0.1, 0.2))),
                encode(Frame(width=10, height=10, data=b"x")),
            ):
                for _ in range(5):
                    session.put(key, payload)
            n_before = sub.received
            time.sleep(1.5)
            assert perc.alive(), perc.output()
            assert sub.received - n_before >= 55, perc.output()
        finally:
            pub.stop.set()
            pub.join(5)
    assert pub.error is None, pub.error
    time.sleep(1.2)  # one more report line with the counts
    counts = [int(x) for x in re.findall(r"bad frames (\d+)", perc.output())]
    assert counts and max(counts) >= 15, perc.output()
    assert perc.stop() in (0, -15), perc.output()


@pytest.mark.parametrize(
    "source, message",
    [
        ("opencv:7", "no camera at index 7"),
        ("opencv:no/such/video.mp4", "no such device or video file"),
        ("usb0", "camera source must be"),
    ],
)
def test_missing_camera_is_one_clear_line(source, message):
    out = cli("perception", "--source", source)
    assert out.returncode == 2, out.stderr
    lines = [x for x in out.stderr.splitlines() if x.strip()]
    assert len(lines) == 1 and message in lines[0] and "Traceback" not in out.stderr, out.stderr


def test_bad_calibration_file_is_one_clear_line(tmp_path):
    (tmp_path / "calib.yaml").write_text("camera_matrix: [1, 2\n")
    (tmp_path / "rig.toml").write_text('[camera]\ncalibration_file = "calib.yaml"\n')
    out = cli("perception", "--config", str(tmp_path / "rig.toml"), "--source", "opencv:7")
    assert out.returncode == 2 and "calib.yaml" in out.stderr and "Traceback" not in out.stderr, out.stderr
    (tmp_path / "rig.toml").write_text('[camera]\ncalibration_file = "missing.yaml"\n')
    out = cli("perception", "--config", str(tmp_path / "rig.toml"))
    assert out.returncode == 2 and "calibration file not found" in out.stderr, out.stderr


def test_a_recorded_video_is_a_camera_source(router, procs, tmp_path):
    """`--source opencv:PATH`: frames from a video file (as a recorded webcam), States out, clean exit at its end."""
    import cv2

    from services.sim.render import Renderer
    from shared.bus import Subscriber, open_session
    from shared.config import load_config

    cfg = load_config()
    r = Renderer(cfg, seed=2)
    rpy, xy = (3 * DEG, -2 * DEG, 0.3 * DEG), (0.07, -0.04)
    path = tmp_path / "rig.avi"
    w = cv2.VideoWriter(
        str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30, (cfg.camera.width, cfg.camera.height), isColor=False
    )
    for _ in range(45):  # 1.5 s of a still scene
        w.write(r.render(rpy, xy))
    w.release()
    with open_session(connect=[router]) as session:
        got: list = []
        states = Subscriber(session, "state", "sim", on_msg=got.append)
        frames = Subscriber(session, "frame", "sim")  # it puts its camera's frames on the bus when asked
        time.sleep(0.5)
        snaps = tmp_path / "snaps"
        perc = procs.start(
            "perception",
            *(
                "--connect",
                router,
                "--source",
                f"opencv:{path}",
                "--snapshot-dir",
                str(snaps),
                "--snapshot-every",
                "3",
                "--publish-frames",
                "2",
            ),
            name="perception",
        )
        assert perc.wait(60) == 0, perc.output()
        time.sleep(0.3)
    assert "end of the video file" in perc.output()
    assert states.received >= 20, perc.output()
    f = frames.latest()
    assert frames.received >= 8 and (f.width, f.height) == (cfg.camera.width, cfg.camera.height)
    assert f.capture_stamp_ns in {m.capture_stamp_ns for m in got}  # the frame of a published state
    # every state valid but the first, whose frame's whole-frame search was the tags' (the puck's is the next)
    assert all(m.plate_valid for m in got) and all(m.valid for m in got[1:])
    good = got[1:]
    # MJPG compression adds to the error: still within the tolerances on average
    assert np.mean([np.degrees(np.abs(np.array(m.plate_rpy_rad) - rpy)) for m in good], axis=0).max() < 0.5
    assert np.mean([np.hypot(m.puck_xy_m[0] - xy[0], m.puck_xy_m[1] - xy[1]) for m in good]) < 0.003
    # annotated snapshots for bring-up: only the newest are kept, each shows the found tags and puck
    shots = sorted(snaps.glob("perception-*.png"))
    assert 3 <= len(shots) <= 20
    shot = cv2.imread(str(shots[-1]))
    assert shot.shape == (cfg.camera.height, cfg.camera.width, 3)
    u, v = (int(x) for x in r.puck_pixel(rpy, xy))
    ring = shot[v - 45 : v + 45, u - 45 : u + 45].astype(int)
    assert ((ring[..., 0] - ring[..., 2]) > 150).any()  # the puck's blue circle is drawn around it
