"""Run integrity against an outsider on the bus (issue 18): forged commands, schedules and liveliness.

Supervisor, learner (the PID baseline) and the fake rig as real processes; a test session plays the
outsider. Each part used to do harm: 1,000 forged commands advanced the run by 1,045 steps and wrote
1,000 forged rows; NaN actions were recorded as null; one Schedule for an unknown run made the learner
close its agent; a forged liveliness token kept a run training after the learner died.
"""

from __future__ import annotations

import json
import math
import time

import pytest

from tests.fake_rig import SupervisorClient, start_supervised_pd_stack

pytestmark = [pytest.mark.timeout(150)]


def test_forged_commands_schedules_and_liveliness_do_no_harm(router, procs, tmp_path):
    from shared import schemas as sc
    from shared.bus import Publisher, Subscriber, declare_alive, open_session

    learner, rig = start_supervised_pd_stack(procs, router, tmp_path)
    with open_session(connect=[router]) as s:
        supervisor = SupervisorClient(s, procs)
        supervisor.wait(lambda st: st["state"] == "idle", 30, "the supervisor")
        rep = supervisor.request({"op": "start", "algo": "pd", "run_id": "f"})
        assert rep["ok"], rep
        supervisor.wait(lambda st: st["state"] == "train" and st["step"] >= 10, 60, "training steps")
        sched = Subscriber(s, "schedule", "sim")
        m = sched.wait_next(3.0)
        assert m is not None and m.learner, m  # the Schedule names the learner that fetched the config
        real = m.learner
        cmd = Publisher(s, "command", "sim")
        fake_sched = Publisher(s, "schedule", "sim")
        t0, step0 = time.monotonic(), supervisor.status()["step"]
        for _ in range(1000):  # the default source, no run id: what `softstewart pub command` sends
            cmd.put(sc.Command(action=(1.0, 1.0)))
        for _ in range(200):  # the right run id from someone else
            cmd.put(sc.Command(action=(1.0, 1.0), run_id="f", sender="outsider"))
        for k in range(20):  # the learner's own identity, a NaN action
            cmd.put(sc.Command(seq=10**9 + k, action=(math.nan, 0.0), run_id="f", sender=real))
        for _ in range(20):  # a Schedule for a run nobody started
            fake_sched.put(sc.Schedule(run_id="nobody", phase="train", step=5))
            time.sleep(0.01)
        time.sleep(1.0)
        st = supervisor.status()
        elapsed = time.monotonic() - t0
        assert st["step"] - step0 <= 10 * elapsed * 1.5 + 5, (st["step"] - step0, elapsed)  # the learner's 10 Hz
        assert sum(st["rejected"].values()) >= 1220 and st["rejected"].get("nan", 0) == 20, st["rejected"]
        # the learner kept its agent and keeps acting for run f
        supervisor.wait(lambda x: x["step"] > st["step"] + 5, 20, "steps after the forgery")
        assert not list((tmp_path / "f" / "learner").glob("prev-*"))
        assert "run nobody" in learner.output()  # refused by the supervisor: ignored, agent kept
        rows = [json.loads(line) for line in (tmp_path / "f" / "transitions.jsonl").read_text().splitlines()]
        acts = [r["action"] for r in rows if r.get("action") is not None]
        assert acts and all(a is not None and all(v is not None and abs(v) <= 1 for v in a) for a in acts)
        assert not any(a == [1.0, 1.0] for a in acts)  # no forged row
        # a forged liveliness token does not keep the run training once the learner is dead
        token = declare_alive(s, "sim", "learner")
        learner.signal(9)
        learner.wait(10)
        t_kill = time.monotonic()
        supervisor.wait(lambda x: x["state"] == "paused" and "service:learner" in x["paused_reasons"], 6, "the pause")
        assert time.monotonic() - t_kill < 4.0
        token.undeclare()
        for x in (sched, cmd, fake_sched):
            x.close()


COPIED = (0.234568, -0.345679)  # the copier's action: no controller writes exactly this


def _copy_the_learner(s, cmds, n: int) -> int:
    """Publish ``n`` Commands that copy the newest sniffed learner Command's sender, run id and state with
    the next seqs (what a passive listener on the bus can do); how many went out."""
    import msgspec

    from shared import schemas as sc
    from shared.topics import topic

    real = cmds.wait_next(3.0)
    assert real is not None and real.mac, real  # the learner seals its commands
    key = topic("command").key("sim")
    for k in range(n):
        s.put(key, msgspec.msgpack.encode(sc.Command(
            seq=real.seq + 1 + k, action=COPIED, source="learner", state_seq=real.state_seq,
            state_capture_ns=real.state_capture_ns, run_id=real.run_id, sender=real.sender,
            mac=real.mac if k % 2 else "")))  # unsealed, or with the MAC of another command
    return n


def test_a_copy_of_the_learners_identity_is_no_step_even_after_a_supervisor_restart(router, procs, tmp_path):
    from shared.bus import Subscriber, open_session
    from shared.rundir import RUN_KEY, read_jsonl

    start_supervised_pd_stack(procs, router, tmp_path)
    sup = next(p for p in procs.items if p.name == "supervisor")
    with open_session(connect=[router]) as s:
        supervisor = SupervisorClient(s, procs)
        supervisor.wait(lambda st: st["state"] == "idle", 30, "the supervisor")
        assert supervisor.request({"op": "start", "algo": "pd", "run_id": "c"})["ok"]
        supervisor.wait(lambda st: st["state"] == "train" and st["step"] >= 10, 60, "training steps")
        cmds = Subscriber(s, "command", "sim")
        assert (tmp_path / "c" / RUN_KEY).stat().st_mode & 0o777 == 0o600
        sent = _copy_the_learner(s, cmds, 20)
        time.sleep(1.0)
        st = supervisor.status()
        assert st["rejected"].get("mac", 0) >= sent, st["rejected"]
        supervisor.wait(lambda x: x["step"] > st["step"] + 5, 20, "the learner's steps after the copies")
        # the supervisor dies; the next one continues the run with the key it finds in the run directory
        sup.signal(9)
        sup.wait(10)
        procs.start("supervisor", "--connect", router, "--runs-dir", str(tmp_path), name="supervisor2")
        st = supervisor.wait(lambda x: x.get("run_id") == "c" and x["state"] == "train", 60, "the continued run")
        supervisor.wait(lambda x: x["step"] >= st["step"] + 5, 30, "the learner's steps on the continued run")
        sent = _copy_the_learner(s, cmds, 20)
        time.sleep(1.0)
        st = supervisor.status()
        assert st["rejected"].get("mac", 0) >= sent, st["rejected"]
        supervisor.wait(lambda x: x["step"] > st["step"] + 5, 20, "the learner's steps after the copies")
        supervisor.request({"op": "stop"})
        cmds.close()
    rows = read_jsonl(tmp_path / "c" / "transitions.jsonl")
    assert not [r["step"] for r in rows if tuple(round(v, 6) for v in r["action"]) == COPIED]
    steps = [r["step"] for r in rows]
    assert steps == list(range(steps[0], steps[-1] + 1))


STATE_MARK = (0.031415, -0.027182)  # the puck where no real state puts it


def test_a_forged_state_under_a_real_seq_does_not_change_the_record(router, procs, tmp_path):
    """States copied with their seq and stamp and another puck, right behind each real one: whichever the
    learner acted on, each step's recorded observation is the one its sealed command carries (the
    supervisor used to look the State up by seq, and record the copy, or cut the step, instead)."""
    import msgspec

    from shared.bus import Subscriber, open_session
    from shared.rundir import read_jsonl
    from shared.topics import topic

    start_supervised_pd_stack(procs, router, tmp_path)
    with open_session(connect=[router]) as s:
        supervisor = SupervisorClient(s, procs)
        supervisor.wait(lambda st: st["state"] == "idle", 30, "the supervisor")
        assert supervisor.request({"op": "start", "algo": "pd", "run_id": "f"})["ok"]
        supervisor.wait(lambda st: st["state"] == "train" and st["step"] >= 10, 60, "training steps")
        seen: dict[int, tuple] = {}
        cmds = Subscriber(s, "command", "sim", on_msg=lambda c: seen.__setitem__(c.stamp_ns, c.obs))
        states = Subscriber(s, "state", "sim")
        key = topic("state").key("sim")
        sent, t_end, last = 0, time.monotonic() + 4.0, -1
        while time.monotonic() < t_end:
            real = states.wait_next(1.0)
            if real is None or real.seq == last:
                continue
            last = real.seq
            for _ in range(3):
                s.put(key, msgspec.msgpack.encode(msgspec.structs.replace(real, puck_xy_m=STATE_MARK)))
                sent += 1
        time.sleep(0.5)
        supervisor.request({"op": "stop"})
        states.close()
        cmds.close()
    assert sent > 50
    rows = [r for r in read_jsonl(tmp_path / "f" / "transitions.jsonl") if r["command_stamp_ns"] in seen]
    assert len(rows) > 20
    differ = [r["step"] for r in rows if not all(
        math.isclose(a, b, abs_tol=1e-9) for a, b in zip(r["obs"], seen[r["command_stamp_ns"]], strict=True))]
    assert not differ, f"{len(differ)} of {len(rows)} steps recorded another observation than their command's"
    steps = [r["step"] for r in rows]
    assert steps == list(range(steps[0], steps[-1] + 1))
