"""Watchdog verdicts from liveliness observations."""

from services.supervisor.watchdog import Watchdog


def test_lost_after_grace_and_back_when_present_again():
    w = Watchdog(["sim", "learner"], grace_s=0.2, now_s=0.0)
    assert w.observe({"sim", "learner"}, 0.05) == []
    assert w.observe({"sim"}, 0.10) == []  # gone, within its grace
    assert w.absent() == {"learner"}
    assert abs(w.next_deadline_s() - 0.30) < 1e-9
    v = w.observe({"sim"}, 0.31)
    assert [(x.kind, x.service) for x in v] == [("lost", "learner")]
    assert w.observe({"sim"}, 0.5) == []  # reported once
    v = w.observe({"sim", "learner"}, 1.0)
    assert [(x.kind, x.service) for x in v] == [("back", "learner")]
    assert abs(v[0].absent_s - 0.9) < 1e-9
    assert w.lost == set() and w.absent() == set()


def test_flicker_within_grace_is_not_a_loss():
    w = Watchdog(["learner"], grace_s=0.2, now_s=0.0)
    w.observe({"learner"}, 0.0)
    w.observe(set(), 0.1)
    assert w.observe({"learner"}, 0.15) == []
    assert w.observe(set(), 0.3) == []  # a new absence starts its own grace
    assert [x.kind for x in w.observe(set(), 0.51)] == ["lost"]


def test_never_seen_service_is_lost_after_grace_from_start_and_unwatched_are_ignored():
    w = Watchdog(["actuation"], grace_s=1.0, now_s=10.0)
    assert w.observe({"other"}, 10.5) == []
    assert [(x.kind, x.service) for x in w.observe({"other"}, 11.0)] == [("lost", "actuation")]
