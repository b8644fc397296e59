"""Typed pub/sub through a real router in this process: decode, drop-and-count bad payloads."""

from __future__ import annotations

import json
import logging
import threading
import time

import pytest

from shared import bus, schemas
from tests.procs import free_port


@pytest.fixture
def sessions():
    ep = f"tcp/127.0.0.1:{free_port()}"
    router = bus.open_session(mode="router", connect=(), listen=(ep,))
    a = bus.open_session(connect=(ep,))
    b = bus.open_session(connect=(ep,))
    yield a, b
    for s in (a, b, router):
        s.close()


def test_typed_round_trip_fills_seq_and_stamp(sessions):
    a, b = sessions
    sub = bus.Subscriber(b, "state", "t1")
    pub = bus.Publisher(a, "state", "t1")
    time.sleep(0.3)
    pub.put(schemas.State(puck_xy_m=(0.01, -0.02), puck_valid=True))
    msg = sub.wait_next(3.0)
    assert msg is not None and msg.puck_xy_m == (0.01, -0.02) and msg.seq == 1 and msg.stamp_ns > 0


def test_garbage_and_wrong_type_are_counted_and_dropped(sessions):
    a, b = sessions
    got = []
    sub = bus.Subscriber(b, "command", "t2", on_msg=got.append)
    pub = bus.Publisher(a, "command", "t2")
    time.sleep(0.3)
    a.put(pub.key, b"\x00garbage")
    a.put(pub.key, bus.encode(schemas.State()))  # valid msgpack, wrong message type
    pub.put(schemas.Command(action=(0.1, 0.2)))
    deadline = time.monotonic() + 3
    while (sub.received < 1 or sub.dropped < 2) and time.monotonic() < deadline:
        time.sleep(0.02)
    assert sub.dropped == 2 and sub.received == 1 and got[0].action == (0.1, 0.2)


def test_rigs_do_not_cross_talk(sessions):
    a, b = sessions
    sub = bus.Subscriber(b, "command", "lab")
    pub = bus.Publisher(a, "command", "sim")
    time.sleep(0.3)
    pub.put(schemas.Command())
    assert sub.wait_next(0.5) is None


def test_publisher_refuses_the_wrong_type(sessions):
    a, _ = sessions
    with pytest.raises(TypeError, match="Command"):
        bus.Publisher(a, "command", "t3").put(schemas.State())


def test_no_router_is_a_clear_error():
    with pytest.raises(bus.BusError, match="cannot reach a zenoh router"):
        bus.open_session(connect=(f"tcp/127.0.0.1:{free_port()}",))


def test_requests_get_their_answer_and_bad_ones_a_refusal_without_stopping_the_answers(sessions, caplog):
    a, b = sessions
    key = "softstewart/t4/rpc"

    def handle(req):
        if req.get("op") == "boom":
            raise RuntimeError("a bug")
        if req.get("op") != "echo":
            raise ValueError(f"unknown op {req.get('op')!r}")
        return {"x": req.get("x")}

    queryable = a.declare_queryable(key)
    stop = threading.Event()

    def serve():
        while not stop.is_set():
            bus.answer_requests(queryable, handle, logging.getLogger("test.rpc"))
            time.sleep(0.01)

    t = threading.Thread(target=serve, daemon=True)
    t.start()
    try:
        time.sleep(0.3)
        assert bus.request(b, key, {"op": "echo", "x": [1, 2]}, timeout_s=3.0) == {"ok": True, "x": [1, 2]}
        assert bus.request(b, key, {"op": "nope"}, timeout_s=3.0) == {"ok": False, "error": "unknown op 'nope'"}
        rep = bus.request(b, key, [1, 2], timeout_s=3.0)
        assert rep["ok"] is False and "JSON object" in rep["error"]
        garbage = next(iter(b.get(key, payload=b"{not json", timeout=3.0)))
        assert json.loads(garbage.ok.payload.to_bytes())["ok"] is False
        with caplog.at_level(logging.ERROR, logger="test.rpc"):
            rep = bus.request(b, key, {"op": "boom"}, timeout_s=3.0)
        assert rep["ok"] is False and "internal error" in rep["error"] and "a bug" in caplog.text
        assert bus.request(b, key, {"op": "echo", "x": 3}, timeout_s=3.0) == {"ok": True, "x": 3}  # still answering
    finally:
        stop.set()
        t.join(5)
        queryable.undeclare()
