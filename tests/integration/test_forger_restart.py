"""A forger publishing Commands for the run while the supervisor restarts is not taken for its learner.

A supervisor that continues a run has had no learner fetch the config from it; it used to trust the
first sender with the run's id, so a forger at 20 Hz got its commands counted as steps (bench_chaos:
32 forged steps after a SIGKILL of the supervisor). The learner that answers for the run's held
commands is bound first.
"""

from __future__ import annotations

import time

import pytest

from bench.bench_chaos import FORGED_ACTION, Forger
from shared.rundir import read_jsonl
from tests.fake_rig import FakeRigProc
from tests.integration.test_crash import Rpc, _learner

pytestmark = [pytest.mark.timeout(150)]


def test_a_forger_during_a_supervisor_restart_gets_no_step(router, procs, tmp_path):
    from shared.bus import open_session

    sup = procs.start("supervisor", "--connect", router, "--runs-dir", str(tmp_path), name="supervisor")
    _learner(procs, router, tmp_path, "learner")
    procs.items.append(FakeRigProc("--connect", router, name="fake_rig"))
    with open_session(connect=[router]) as s:
        rpc = Rpc(s, procs)
        assert rpc({"op": "start", "algo": "pd", "run_id": "f"})["ok"]
        rpc.wait(lambda st: st["state"] == "train" and st["step"] >= 20, 60, "training steps")
        with Forger(s, "f") as forger:
            time.sleep(0.5)
            sup.signal(9)
            sup.wait(10)
            time.sleep(1.0)
            procs.start("supervisor", "--connect", router, "--runs-dir", str(tmp_path), name="supervisor2")
            st = rpc.wait(lambda st: st.get("run_id") == "f" and st["state"] == "train", 60, "the continued run")
            rpc.wait(lambda now: now["step"] >= st["step"] + 15, 30, "the learner's steps")
        assert forger.sent > 40
        rpc({"op": "stop"})
    rows = read_jsonl(tmp_path / "f" / "transitions.jsonl")
    forged = [r["step"] for r in rows if tuple(round(v, 6) for v in r["action"]) == FORGED_ACTION]
    assert not forged, f"forged commands counted as steps {forged[:10]}"
    steps = [r["step"] for r in rows]
    assert steps == list(range(steps[0], steps[-1] + 1))
