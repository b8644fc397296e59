"""`softstewart record` writes an MCAP the `mcap` reader opens; `softstewart replay` drives perception to the same states.

Live: router, sim, perception and actuation, the puck rolled by a few tilt
commands, recorded for a few seconds. Every topic must be a channel with its
schema, and each single-publisher topic's sequence numbers must run without a
gap (every published message was written), but for frames the recorder says it
dropped (its writer fell behind) or lost on the way (seq gaps where they arrived).
The recorded frames must give perception's estimator the recorded states
exactly, and replayed on a fresh router they must drive a fresh perception to
the same puck and plate.
"""

from __future__ import annotations

import json
import math
import re
import threading
import time

import pytest

from tests.procs import free_port, wait_port

pytestmark = [pytest.mark.timeout(200)]

RECORD_S = 4.0


def test_record_reads_back_with_schemas_and_counts_and_replay_gives_the_same_states(router, procs, tmp_path):
    from mcap.reader import make_reader

    from services.recorder.mcapio import decode
    from shared import schemas as s
    from shared.bus import Publisher, Subscriber, alive_services, open_session
    from shared.topics import ONE_PUBLISHER

    # the base tag is measured on every frame, not every n-th, so that a fresh perception's estimate
    # does not depend on which frame its count started at
    conf = tmp_path / "perception.toml"
    conf.write_text("[perception]\nbase_tag_every_n = 1\n")
    link = tmp_path / "ttyDXL"
    sim = procs.start("sim", "serve", "--servo-link", str(link), "--connect", router, "--start", "0.05", "0.03",
                      name="sim")
    procs.start("perception", "--connect", router, "--config", str(conf), name="perception")
    sim.wait_for_path(link, 60, logs=procs.dump)
    procs.start("actuation", "--port", str(link), "--connect", router, "--sim-clock", name="actuation")
    out = tmp_path / "rec.mcap"
    with open_session(connect=[router]) as session:
        states = Subscriber(session, "state", "sim")
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not (
            {"sim", "perception", "actuation"} <= alive_services(session, "sim")
            and (st := states.latest()) is not None and st.valid
        ):
            time.sleep(0.2)
        assert states.latest() is not None and states.latest().valid, procs.dump()
        rec = procs.start("record", "-o", str(out), "--seconds", str(RECORD_S), "--connect", router, name="record")
        deadline = time.monotonic() + 60
        while "recording" not in rec.output() and time.monotonic() < deadline and rec.alive():
            time.sleep(0.1)  # its subscriptions are declared before it says so
        assert "recording" in rec.output(), procs.dump()
        # roll the puck: tilt one way, then the other, then level (commands at 20 Hz keep actuation tracking)
        pub = Publisher(session, "command", "sim")
        for action in [(0.6, -0.4)] * 16 + [(-0.6, 0.5)] * 16 + [(0.0, 0.0)] * 10:
            pub.put(s.Command(action=action, source="teleop"))
            time.sleep(0.05)
        assert rec.wait(RECORD_S + 60) == 0, procs.dump()
        states.close()

    # --- read back with the mcap package's reader ---------------------------------------------------
    with open(out, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        chans = {c.metadata["topic"]: c for c in summary.channels.values()}
        from shared.topics import TOPICS

        assert set(chans) == set(TOPICS)
        for name, ch in chans.items():
            sc = summary.schemas[ch.schema_id]
            assert sc.encoding == "jsonschema" and json.loads(sc.data)["type"] == "object", name
            assert ch.message_encoding == "json" and ch.topic == TOPICS[name].key("sim")
        assert summary.schemas[chans["frame"].schema_id].name == "foxglove.RawImage"
        counts = summary.statistics.channel_message_counts
        seqs: dict[str, list[int]] = {}
        recorded: dict[str, list] = {}
        for _sc, ch, m in reader.iter_messages():
            name = ch.metadata["topic"]
            msg = decode(name, m.data)
            seqs.setdefault(name, []).append(m.sequence)  # the message's seq (a frame record has no field for it)
            recorded.setdefault(name, []).append(msg)
    # every message published while it listened was written, or (frames, when the writer falls behind on a
    # starved machine) dropped, or lost on the way (the bus drops rather than blocks a congested publisher:
    # 2 of 174 frames on a Zen 1), each counted in the recorder's last line
    m = re.search(r"dropped (\{.*?\})", rec.output())
    dropped = json.loads(m.group(1)) if m else {}
    m = re.search(r"lost on the way \(seq gaps, the bus was congested\) (\{.*?\})", rec.output())
    lost = json.loads(m.group(1)) if m else {}
    assert set(dropped) <= {"frame"} and set(lost) <= {"frame"}, rec.output()
    for name in sorted(ONE_PUBLISHER):
        got = sorted(seqs.get(name, []))
        assert len(got) == counts.get(chans[name].id, 0), name
        assert got and len(set(got)) == len(got), name
        gaps = (got[-1] - got[0] + 1) - len(got)
        assert gaps <= dropped.get(name, 0) + lost.get(name, 0), f"{name}: {gaps} missing, {rec.output()}"
    assert lost.get("frame", 0) <= 0.1 * len(seqs["frame"]), lost
    assert dropped.get("frame", 0) <= 0.5 * len(seqs["frame"]), dropped
    assert len(seqs["frame"]) >= 30 * RECORD_S * 0.5  # the sim renders at 60 Hz
    moving = [math.hypot(*m.puck_vel_mps) for m in recorded["state"] if m.puck_valid]
    assert max(moving) > 0.02, "the puck did not roll; the comparison below would be trivial"

    # --- replay the frames to a fresh perception on a fresh router -------------------------------------
    port2 = free_port()
    router2 = f"tcp/127.0.0.1:{port2}"
    procs.start("router", "--listen", router2, name="router2")
    assert wait_port(port2, 15)
    procs.start("perception", "--connect", router2, "--config", str(conf), name="perception2")
    replayed: list = []
    lock = threading.Lock()

    def keep(m):
        with lock:
            replayed.append(m)

    with open_session(connect=[router2]) as s2:
        sub = Subscriber(s2, "state", "sim", on_msg=keep)
        deadline = time.monotonic() + 60
        while "perception" not in alive_services(s2, "sim") and time.monotonic() < deadline:
            time.sleep(0.2)
        time.sleep(0.5)
        rp = procs.start("replay", str(out), "frame", "--connect", router2, name="replay")
        assert rp.wait(RECORD_S + 60) == 0, procs.dump()
        time.sleep(1.0)
        sub.close()
    offset = int(re.search(r"stamps shifted by (-?\d+) ns", rp.output()).group(1))
    assert f'"frame": {len(seqs["frame"])}' in rp.output()  # every recorded frame was put back

    # the recording holds the very frames perception saw: the same estimator, given the frames the live
    # perception processed in the order it processed them, makes the very states it published
    import numpy as np

    from services.perception.calibration import intrinsics
    from services.perception.estimator import Estimator
    from shared.config import load_config

    cfg = load_config("center", conf)
    intr = intrinsics(cfg.camera)
    est = Estimator(cfg, intr.K, intr.dist)
    frames = {f.capture_stamp_ns: f for f in recorded["frame"]}
    # its searches start where it found tags and puck in the frame before, so it falls in step with the live
    # estimator after a few frames; from then on, given the same frames, it must give the same states. A
    # frame the recorder dropped (if the writer fell behind) puts them out of step until they meet again
    in_step, checked, steps_in_step = False, 0, 0
    for m in recorded["state"]:
        f = frames.get(m.capture_stamp_ns)
        if f is None:
            in_step = False
            continue
        b = est.process(np.frombuffer(f.data, np.uint8).reshape(f.height, f.width), f.capture_stamp_ns)
        same = (m.puck_valid, m.plate_valid, m.puck_xy_m, m.plate_rpy_rad) == (
            b.puck_valid, b.plate_valid, b.puck_xy_m, b.plate_rpy_rad)
        if in_step:
            assert same, (m, b)
            checked += 1
            steps_in_step += 1
            if steps_in_step > 40:  # the velocity filter has forgotten the frames before too
                assert math.dist(m.puck_vel_mps, b.puck_vel_mps) < 1e-6, (m, b)
        elif same:
            in_step, steps_in_step = True, 0
    est.close()
    assert checked >= 0.3 * len(recorded["state"]), (checked, len(recorded["state"]))
    print(json.dumps({"states": len(recorded["state"]), "reproduced_exactly": checked}))

    # and on the bus: a fresh perception fed by `replay` tracks the same puck and plate. It skips other
    # frames than the live one did (both take the newest), and its tag and puck searches start where it
    # found them last, so it agrees to within tracking noise, not to the bit
    live = {m.capture_stamp_ns: m for m in recorded["state"]}
    with lock:
        rep = [restamped(m, -offset) for m in replayed]
    pairs = [(live[b.capture_stamp_ns], b) for b in rep if b.capture_stamp_ns in live][10:]
    assert len(pairs) >= 0.5 * len(live), (len(pairs), len(live))
    d_mm = [1e3 * math.dist(a.puck_xy_m, b.puck_xy_m) for a, b in pairs]
    d_deg = [math.degrees(max(abs(x - y) for x, y in zip(a.plate_rpy_rad, b.plate_rpy_rad, strict=True)))
             for a, b in pairs]
    stats = {"frames_compared": len(pairs), "puck_max_diff_mm": round(max(d_mm), 3),
             "plate_max_diff_deg": round(max(d_deg), 4),
             "same_validity": sum((a.puck_valid, a.plate_valid) == (b.puck_valid, b.plate_valid) for a, b in pairs)}
    print(json.dumps(stats))
    assert stats["same_validity"] == len(pairs) and max(d_mm) < 3.0 and max(d_deg) < 1.5, stats


def restamped(m, offset_ns: int):
    """State ``m`` with its capture stamp moved by ``offset_ns`` (back to the recording's clock)."""
    import msgspec

    return msgspec.structs.replace(m, capture_stamp_ns=m.capture_stamp_ns + offset_ns)
