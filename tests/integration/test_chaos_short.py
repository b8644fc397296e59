"""The chaos bench's short part in the suite: fuzz the run's topics, nothing forged counts, nobody dies.

Supervisor, learner (PID baseline) and the fake rig as processes; this test publishes malformed and
decodable-but-hostile payloads (bench/bench_chaos.py's generators, a few hundred in all) on every topic
the supervisor and the learner subscribe to. The full fuzz (100,000 per topic), the kills and the soak
are the bench itself.
"""

from __future__ import annotations

import json
import math
import random
import time

import msgspec
import pytest

from shared import schemas as sc
from tests.fake_rig import FakeRigProc

pytestmark = [pytest.mark.timeout(150)]


def test_fuzzing_the_run_topics_accepts_no_forged_step_and_kills_no_service(router, procs, tmp_path):
    from bench.bench_chaos import COPIED_ACTION, FORGED_ACTION, SUBSCRIBED, hostile, malformed
    from shared.bus import Subscriber, open_session, request
    from shared.topics import query_key, topic

    sup = procs.start("supervisor", "--connect", router, "--runs-dir", str(tmp_path), name="supervisor")
    learner = procs.start("learner", "--connect", router, "--set", f'supervisor.runs_dir="{tmp_path}"',
                          name="learner")
    rig = FakeRigProc("--connect", router, name="fake_rig")
    procs.items.append(rig)
    with open_session(connect=[router]) as s:
        def status():
            try:
                return request(s, query_key("sim"), {"op": "status"}, timeout_s=3.0)
            except Exception:
                return {}

        deadline = time.monotonic() + 30
        while status().get("state") != "idle" and time.monotonic() < deadline:
            time.sleep(0.2)
        assert request(s, query_key("sim"), {"op": "start", "algo": "pd", "run_id": "z"}, timeout_s=5.0)["ok"]
        deadline = time.monotonic() + 60
        while status().get("step", 0) < 10 and time.monotonic() < deadline:
            time.sleep(0.2)
        sched = Subscriber(s, "schedule", "sim")
        m = sched.wait_next(3.0)
        assert m is not None and m.learner
        real = {"n": 0}
        cmds = Subscriber(s, "command", "sim",
                          on_msg=lambda c: real.__setitem__("n", real["n"] + (c.sender == m.learner)))
        time.sleep(0.3)
        st0, n0 = status(), real["n"]
        rng = random.Random(1)
        names = sorted(set(SUBSCRIBED["supervisor"]) | set(SUBSCRIBED["learner"]))
        copied = 0  # hostile commands with the learner's own identity: the subscriber counts them too
        for name in names:
            key = topic(name).key("sim")
            good = hostile(name, 30, rng, "z", m.learner)
            if name == "command":
                copied = sum(msgspec.msgpack.decode(b, type=sc.Command).sender == m.learner for b in good)
            for b in malformed(30, rng) + good:
                s.put(key, b)
            time.sleep(0.05)
        time.sleep(1.5)
        st1, n1 = status(), real["n"]
        cmds.close()
        sched.close()
        assert st1["state"] == "train", st1
        own = n1 - n0 - copied  # the real learner's commands in the window
        assert st1["step"] - st0["step"] <= own, (st1["step"] - st0["step"], own)  # 0 forged steps
        assert sum(st1["rejected"].values()) >= 30, st1["rejected"]
        assert sup.alive() and learner.alive() and rig.alive()
        rows = [json.loads(x) for x in (tmp_path / "z" / "transitions.jsonl").read_text().splitlines()]
        assert all(all(v is not None and math.isfinite(v) and abs(v) <= 1 for v in r["action"]) for r in rows)
        # not even the hostile commands that copy the learner's identity: they lack the run key's MAC
        marked = [tuple(round(v, 6) for v in r["action"]) for r in rows]
        assert copied and COPIED_ACTION not in marked and FORGED_ACTION not in marked
