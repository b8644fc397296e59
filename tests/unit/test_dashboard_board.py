"""The dashboard's board: what the page is told, from the messages it was fed."""

from __future__ import annotations

from services.dashboard.hub import PATH_KEPT, Board, Rates
from shared import schemas as s


def feed_step(b: Board, step: int, xy, phase="train", run_id="r1"):
    b.on_schedule(s.Schedule(run_id=run_id, step=step, phase=phase))
    b.on_state(s.State(puck_xy_m=xy, puck_valid=True, plate_valid=True))


def test_the_error_series_has_one_point_per_control_step_in_centimetres():
    b = Board()
    b.on_setpoint(s.Setpoint(xy_m=(0.0, 0.0)))
    b.on_learner_stats(s.LearnerStats(reward=-0.5))
    for step, xy in [(0, (0.03, 0.04)), (0, (0.06, 0.08)), (1, (0.0, 0.01)), (2, (0.0, 0.0))]:
        feed_step(b, step, xy)
    snap = b.snapshot(0, -1, -1)
    # step 0: mean of 5 cm and 10 cm; step 1: 1 cm; step 2 is still open (its step has not ended)
    assert snap["series"] == [(0, 7.5, -0.5), (1, 1.0, -0.5)]
    assert snap["run_id"] == "r1" and snap["series_next"] == 2
    # the next snapshot sends only what is new
    feed_step(b, 3, (0.0, 0.02))
    again = b.snapshot(snap["series_next"], snap["epoch"], snap["marks_total"])
    assert again["series"] == [(2, 0.0, -0.5)] and again["marks"] is None


def test_no_error_points_outside_training_and_evaluation_or_without_a_seen_puck():
    b = Board()
    b.on_setpoint(s.Setpoint(xy_m=(0.0, 0.0)))
    for step in range(3):
        feed_step(b, step, (0.01, 0.0), phase="paused")
    b.on_state(s.State(puck_xy_m=(0.05, 0.0), puck_valid=False))
    assert b.snapshot(0, -1, -1)["series"] == []


def test_a_new_run_starts_a_new_series_and_marks_phase_changes_not_setpoints():
    b = Board()
    b.on_setpoint(s.Setpoint(xy_m=(0.0, 0.0)))
    for step in range(4):
        feed_step(b, step, (0.01, 0.0))
    b.on_run_event(s.RunEvent(run_id="r1", kind="fault", step=2, detail="buckle"))
    b.on_run_event(s.RunEvent(run_id="r1", kind="setpoint", step=3))
    first = b.snapshot(0, -1, -1)
    assert [m["kind"] for m in first["marks"]] == ["fault"]
    b.on_run_event(s.RunEvent(run_id="r2", kind="start", step=0))
    for step in range(3):
        feed_step(b, step, (0.02, 0.0), run_id="r2")
    second = b.snapshot(first["series_next"], first["epoch"], first["marks_total"])
    assert second["epoch"] != first["epoch"] and second["run_id"] == "r2"
    assert [p[0] for p in second["series"]] == [0, 1] and [m["kind"] for m in second["marks"]] == ["start"]


def test_the_path_keeps_the_newest_positions_only():
    b = Board()
    for i in range(PATH_KEPT + 10):
        b.on_state(s.State(puck_xy_m=(i * 1e-4, 0.0), puck_valid=True))
    path = b.snapshot(0, -1, -1)["path"]
    assert len(path) == PATH_KEPT and path[-1][0] == round((PATH_KEPT + 9) * 1e-4, 5)


def test_rates_are_messages_per_second_over_the_window():
    t = [0.0]
    r = Rates(window_s=2.0, clock=lambda: t[0])
    r.update({"state": 0})
    t[0] = 1.0
    assert r.update({"state": 60}) == {"state": 60.0}
    t[0] = 3.0
    assert r.update({"state": 180}) == {"state": 60.0}


def test_the_camera_view_thins_its_frames_while_the_loop_misses_deadlines_and_recovers_when_it_holds():
    from services.dashboard.hub import FrameThrottle

    t = FrameThrottle(window_steps=50, max_miss_frac=0.02, min_scale=0.125, quiet_windows=3)
    assert t.update(0, 0) == 1.0
    assert t.update(50, 1) == 1.0  # one miss in 50 steps is within budget
    assert t.update(60, 3) == 0.5  # two more, ten steps on: halved at once
    assert t.update(70, 6) == 0.25
    for m in (9, 12, 15, 18):
        t.update(80, m)
    assert t.scale == 0.125  # never below the floor
    # three whole windows without a miss double it back, one step at a time
    step = 80
    for want in (0.25, 0.5, 1.0):
        for _ in range(3):
            step += 50
            t.update(step, 18)
        assert t.scale == want
    assert t.update(step + 500, 18) == 1.0
    # a new run (the step goes back) starts a fresh window, not a burst of misses
    assert t.update(3, 0) == 1.0 and t.update(40, 0) == 1.0


def test_the_page_is_told_how_thin_its_frames_are():
    b = Board()
    b.on_learner_stats(s.LearnerStats(step=10, deadline_misses=0))
    assert b.snapshot(0, -1, -1)["frame_scale"] == 1.0
    b.on_learner_stats(s.LearnerStats(step=20, deadline_misses=5))
    assert b.snapshot(0, -1, -1)["frame_scale"] == 0.5 == b.frame_scale()
