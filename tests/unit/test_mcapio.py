"""Bus messages survive the trip into MCAP records and back, with a schema a viewer can label."""

from __future__ import annotations

import json

import numpy as np
import pytest

from services.recorder import mcapio
from shared import schemas as s
from shared.topics import TOPICS

SAMPLES = {
    "state": s.State(seq=3, stamp_ns=10, capture_stamp_ns=9, puck_xy_m=(0.01, -0.02), puck_vel_mps=(0.1, 0.2),
                     plate_rpy_rad=(0.01, 0.02, 0.0), puck_valid=True, plate_valid=True),
    "learner_stats": s.LearnerStats(step=5, mode="eval", plan_ms_p50=1.5, losses={"model": 0.25}),
    "detections": s.Detections(capture_stamp_ns=9, tag_ids=(0, 1), tag_corners_px=tuple(range(16)),
                               puck_found=True, puck_uv_px=(3.5, 4.5), plate_to_px=tuple(float(i) for i in range(9))),
    "fault": s.Fault(kind="wear", level=0.5),
}


@pytest.mark.parametrize("name", sorted(TOPICS))
def test_every_topic_round_trips_with_an_object_schema_naming_its_fields(name):
    msg = SAMPLES.get(name) or TOPICS[name].type(seq=7, stamp_ns=123)
    if name == "frame":
        msg = s.Frame(seq=1, stamp_ns=2, capture_stamp_ns=5_000_000_123, width=4, height=3, data=bytes(range(12)))
    title, raw = mcapio.schema(name)
    sc = json.loads(raw)
    assert sc["type"] == "object" and title == sc["title"]
    back = mcapio.decode(name, mcapio.encode(name, msg))
    if name == "frame":
        assert title == "foxglove.RawImage"
        assert (back.capture_stamp_ns, back.width, back.height, back.data) == (5_000_000_123, 4, 3, bytes(range(12)))
        return
    assert set(sc["properties"]) == set(msg.__struct_fields__)
    assert back == msg
    assert json.loads(mcapio.encode(name, msg))["seq"] == msg.seq  # named fields, not the wire's array


def test_png_frames_are_lossless_compressed_images():
    img = np.random.default_rng(0).integers(0, 256, (6, 8), dtype=np.uint8)
    f = s.Frame(capture_stamp_ns=42, width=8, height=6, data=img.tobytes())
    rec = mcapio.encode("frame", f, "png")
    assert json.loads(rec)["format"] == "png" and mcapio.schema("frame", "png")[0] == "foxglove.CompressedImage"
    assert mcapio.decode("frame", rec).data == img.tobytes()
    with pytest.raises(ValueError, match="frame format"):
        mcapio.encode("frame", f, "gif")


def test_a_record_of_the_wrong_type_is_refused():
    with pytest.raises(Exception):  # noqa: B017 - msgspec's ValidationError
        mcapio.decode("state", b'{"seq": "x"}')
    with pytest.raises(ValueError, match="mono8"):
        mcapio.decode("frame", json.dumps({"timestamp": {"sec": 0, "nsec": 0}, "width": 4, "height": 4,
                                           "encoding": "mono8", "step": 4, "data": ""}).encode())


def test_shifting_stamps_keeps_their_differences_and_clears_seq():
    m = s.Command(seq=9, stamp_ns=1000, state_capture_ns=900, action=(0.1, 0.2))
    out = mcapio.shift_stamps(m, 50)
    assert (out.seq, out.stamp_ns, out.state_capture_ns, out.action) == (0, 1050, 950, (0.1, 0.2))


def test_jpeg_frames_give_perception_the_puck_and_plate_it_finds_on_the_raw_frames():
    """`just up record=1` keeps JPEG frames: lossy, but perception must find the same rig in them."""
    import math

    from services.perception.calibration import intrinsics
    from services.perception.estimator import Estimator
    from services.sim.render import Renderer
    from shared.config import load_config

    cfg = load_config()
    r = Renderer(cfg, seed=0)
    intr = intrinsics(cfg.camera)
    raw_est, jpeg_est = Estimator(cfg, intr.K, intr.dist), Estimator(cfg, intr.K, intr.dist)
    sizes = []
    try:
        for i in range(3):
            img = r.render((0.04 * math.sin(i), -0.03 * math.cos(i), 0.0), (0.05 * i - 0.05, 0.03 * i))
            f = s.Frame(capture_stamp_ns=1_000_000_000 + i * 16_666_667, width=img.shape[1], height=img.shape[0],
                        data=img.tobytes())
            rec = mcapio.encode("frame", f, "jpeg")
            sizes.append(len(rec))
            back = mcapio.decode("frame", rec)
            assert (back.width, back.height, back.capture_stamp_ns) == (f.width, f.height, f.capture_stamp_ns)
            if i == 0:  # the first frame finds the tags; the puck's whole-frame search is the next frame's
                raw_est.process(img, f.capture_stamp_ns - 8_000_000)
                jpeg_est.process(np.frombuffer(back.data, np.uint8).reshape(back.height, back.width),
                                 f.capture_stamp_ns - 8_000_000)
            a = raw_est.process(img, f.capture_stamp_ns)
            b = jpeg_est.process(np.frombuffer(back.data, np.uint8).reshape(back.height, back.width),
                                 f.capture_stamp_ns)
            assert a.puck_valid and a.plate_valid and (b.puck_valid, b.plate_valid) == (True, True)
            assert math.dist(a.puck_xy_m, b.puck_xy_m) < 1e-3  # within a millimetre: JPEG's loss stays below what tracking resolves
            assert max(abs(x - y) for x, y in zip(a.plate_rpy_rad, b.plate_rpy_rad, strict=True)) < math.radians(0.5)
    finally:
        raw_est.close()
        jpeg_est.close()
    assert json.loads(rec)["format"] == "jpeg" and mcapio.schema("frame", "jpeg")[0] == "foxglove.CompressedImage"
    assert max(sizes) < len(f.data) / 6  # base64 and all, a sixth of the raw frame at most


def test_a_recording_thinned_to_10_hz_keeps_10_of_the_sims_60_frames_a_second_whatever_the_jitter():
    from services.recorder.service import Thinner

    rng = np.random.default_rng(1)
    th = Thinner(10.0)
    t = (np.arange(600) * 16_666_667 + rng.integers(-3_000_000, 3_000_000, 600)).tolist()  # 10 s at 60 Hz
    kept = [x for x in t if th.keep(x)]
    assert len(kept) in (100, 101) and th.thinned == 600 - len(kept)
    assert min(np.diff(kept)) > 0.06e9  # never two in a burst
    # after a gap (the sim paused), the next frame is kept and the grid starts from it
    assert th.keep(t[-1] + 5_000_000_000) and not th.keep(t[-1] + 5_050_000_000)
    assert all(Thinner(0).keep(x) for x in t[:10])
    with pytest.raises(ValueError, match="frame rate"):
        Thinner(-1)


def test_seq_gaps_count_the_messages_that_never_arrived_but_not_thinned_ones_or_a_restart():
    from services.recorder.service import SeqGaps

    g = SeqGaps()
    for seq in (5, 6, 9, 10):  # 7 and 8 lost (the first seen may start anywhere)
        g.see(seq)
    assert g.lost == 2
    g.see(14, skipped=2)  # 11-13: two thinned, one lost
    g.see(1)  # the publisher started again
    g.see(2)
    assert g.lost == 3


class _Sample:
    def __init__(self, raw):
        self.payload = type("Payload", (), {"to_bytes": lambda _self: raw})()


class _Session:
    """Hands a recorder's subscriber callbacks to the test, by topic (no bus)."""

    def __init__(self):
        self.handlers = {}

    def declare_subscriber(self, key, handler):
        self.handlers[key.rsplit("/", 1)[-1]] = handler
        return type("Sub", (), {"undeclare": lambda _self: None})()


def test_the_recorder_counts_frames_lost_on_the_way_apart_from_those_it_thinned_or_dropped(tmp_path):
    import msgspec

    from services.recorder import service
    from services.recorder.service import Recorder

    now = [0]
    sess = _Session()
    rec = Recorder(sess, "sim", ["frame", "fault"], tmp_path / "r.mcap", frame_hz=30.0, clock=lambda: now[0])
    enc = msgspec.msgpack.Encoder()
    frame = s.Frame(width=4, height=2, data=bytes(8))
    for seq in (1, 2, 3, 4, 7, 8, 9, 10, 11, 12):  # 60 Hz; 5 and 6 never arrive
        now[0] = seq * 16_666_667
        sess.handlers["frame"](_Sample(enc.encode(msgspec.structs.replace(frame, seq=seq))))
    now[0] = 10**9  # past the thinning grid: kept, then found undecodable
    sess.handlers["frame"](_Sample(b"\x93not a frame"))
    for seq in (1, 5):  # several processes publish faults: their seq gaps are not losses
        sess.handlers["fault"](_Sample(enc.encode(s.Fault(kind="wear", level=0.5, seq=seq))))
    counts = rec.close()
    assert rec.thinned >= 4 and counts["frame"] + rec.thinned == 10 and counts["fault"] == 2
    assert rec.dropped == {"frame": 1, "fault": 0}
    assert rec.lost == {"frame": 2}
    assert "fault" in service.TOPICS and "fault" not in service.ONE_PUBLISHER


def test_a_stopped_recorder_finishes_its_file_in_time_even_with_frames_still_queued(tmp_path, monkeypatch):
    import time

    import msgspec
    from mcap.reader import make_reader

    from services.recorder import service
    from services.recorder.service import Recorder

    real = mcapio.encode
    monkeypatch.setattr(mcapio, "encode", lambda *a: (time.sleep(0.1), real(*a))[1])  # a starved writer
    sess = _Session()
    rec = Recorder(sess, "sim", ["frame"], tmp_path / "r.mcap")
    frame = s.Frame(width=4, height=2, data=bytes(8))
    for seq in range(1, 41):
        sess.handlers["frame"](_Sample(msgspec.msgpack.encode(msgspec.structs.replace(frame, seq=seq))))
    t0 = time.monotonic()
    counts = rec.close(drain_s=0.5)
    assert time.monotonic() - t0 < 2.0  # not the 4 s the queue would take
    assert 0 < counts["frame"] < 40 and counts["frame"] + rec.dropped["frame"] == 40
    assert "still queued" in rec.last_error and service.DRAIN_S < 10  # the launcher's SIGKILL comes at 10 s
    with open(tmp_path / "r.mcap", "rb") as f:  # a whole file: its summary is there
        summary = make_reader(f).get_summary()
    assert sum(summary.statistics.channel_message_counts.values()) == counts["frame"]
