"""Which Commands the supervisor counts as steps, and which liveliness it believes (issue 18, part 2)."""

from __future__ import annotations

import math

from services.supervisor.acceptance import StepGate, traffic_alive
from shared import schemas as s


def _c(seq, action=(0.1, -0.2), **kw):
    return s.Command(seq=seq, action=action, source=kw.get("source", "learner"), run_id=kw.get("run_id", "r"),
                     sender=kw.get("sender", "L"))


def test_only_the_runs_learner_with_finite_in_range_actions_and_rising_seq_makes_steps():
    g = StepGate("r", learner="L")
    assert g.admit(_c(1)) == ""
    # 1,000 forged commands with the default source (no run id, no identity) add nothing
    assert all(g.admit(s.Command(seq=k, action=(0.5, 0.5))) for k in range(2, 1002))
    assert g.rejected == {"run": 1000}
    assert "not the run's learner" in g.admit(_c(2, sender="X"))
    assert "run" in g.admit(_c(2, run_id="other"))
    assert "not a step" in g.admit(_c(2, source="teleop"))
    assert "non-finite" in g.admit(_c(2, action=(math.nan, 0.0)))
    assert "non-finite" in g.admit(_c(2, action=(0.0, math.inf)))
    assert "outside" in g.admit(_c(2, action=(1.5, 0.0)))
    assert "duplicate" in g.admit(_c(1))
    assert g.admit(_c(2)) == "" and g.counted == 2
    assert sum(g.rejected.values()) == 1007


def test_one_forged_huge_seq_is_refused_and_the_real_learner_goes_on():
    g = StepGate("r", learner="L")
    assert g.admit(_c(10), now_s=0.0) == ""
    assert "more than its sender can have sent" in g.admit(_c(2**62), now_s=0.5)  # the fuzz's copy of its identity
    assert g.admit(_c(11), now_s=0.6) == ""  # not taken for a replay
    # a learner cut off for a long while (a router restart) comes back further ahead: still its own
    assert g.admit(_c(11 + 20 * 15 * 60), now_s=0.6 + 20 * 60) == ""
    assert g.counted == 3 and g.rejected == {"seq": 1}


def test_a_new_learner_binds_and_the_old_one_no_longer_counts_first_use_when_unbound():
    g = StepGate("r")
    assert g.admit(_c(5, sender="A")) == "" and g.learner == "A"  # nobody fetched the config: first use
    assert g.bind("B") == "A"
    assert "not the run's learner" in g.admit(_c(6, sender="A"))
    assert g.admit(_c(1, sender="B")) == ""  # its own sequence starts afresh


def test_a_liveliness_token_without_traffic_is_not_alive():
    alive = {"learner", "sim"}
    since = {"learner": 0.0, "sim": 0.0}
    assert traffic_alive(alive, since, {}, 1.0, window_s=2.0) == {"learner", "sim"}  # grace for a new token
    assert traffic_alive(alive, since, {}, 2.5, window_s=2.0) == {"sim"}  # a forged token, no messages
    assert traffic_alive(alive, since, {"learner": 2.0}, 2.5, window_s=2.0) == {"learner", "sim"}
    assert traffic_alive(alive, since, {"learner": 2.0}, 4.5, window_s=2.0) == {"sim"}  # the learner died


def test_with_a_run_key_a_copied_identity_without_the_mac_is_no_step_and_uses_no_seq():
    from shared import runkey

    key = runkey.derive(runkey.KeyPair(), runkey.KeyPair().public, "r", "L")
    g = StepGate("r", learner="L", key=key)
    assert g.admit(runkey.seal(key, _c(1)), now_s=0.0) == ""
    # the learner's identity, run id and a fresh seq, copied off the bus: no MAC, or a made-up one
    assert "MAC" in g.admit(_c(2), now_s=0.1)
    assert "MAC" in g.admit(s.Command(**{**{f: getattr(_c(3), f) for f in s.Command.__struct_fields__},
                                          "mac": "00" * runkey.MAC_BYTES}), now_s=0.1)
    other = runkey.derive(runkey.KeyPair(), runkey.KeyPair().public, "r", "L")
    assert "MAC" in g.admit(runkey.seal(other, _c(4)), now_s=0.1)  # sealed under someone else's key
    assert g.rejected == {"mac": 3}
    # none of them used up a seq: the learner's own next command (seq 2) is its step
    assert g.admit(runkey.seal(key, _c(2)), now_s=0.2) == "" and g.counted == 2
    # a new learner binding without a key (an older one) sends unsealed commands again
    g.bind("B")
    assert g.key is None and g.admit(_c(1, sender="B"), now_s=0.3) == ""
