"""The launcher's restart policy and its own files, with stand-in processes (no service is started)."""

from __future__ import annotations

import errno
import json

from services.launcher import service as launcher
from services.launcher.service import HEALTHY_S, Up, parse_args


class FakeProc:
    def __init__(self, pid: int, rc: int | None = None):
        self.pid, self.returncode = pid, rc

    def poll(self):
        return self.returncode


def _up(tmp_path, monkeypatch, clock):
    _, o = parse_args([f"runs={tmp_path}", "max_restarts=2"])
    u = Up(o)
    pids = iter(range(1000, 2000))

    def start(svc, logs, extra=None):
        svc.proc = FakeProc(next(pids))
        svc.history.append(clock[0])

    monkeypatch.setattr(launcher.Service, "start", start)
    monkeypatch.setattr(launcher.time, "monotonic", lambda: clock[0])
    for svc in u.services:
        svc.start(u.dir)
    return u


def _die_and_restart(u, clock, name):
    svc = next(s for s in u.services if s.name == name)
    svc.proc.returncode = -9
    u.check_children()  # schedules the restart after the backoff
    clock[0] += 60.0
    u.check_children()
    return svc


def test_the_restart_budget_is_whole_again_after_a_healthy_period(tmp_path, monkeypatch):
    clock = [1000.0]
    u = _up(tmp_path, monkeypatch, clock)
    learner = _die_and_restart(u, clock, "learner")
    learner = _die_and_restart(u, clock, "learner")
    assert learner.restarts == 2 and learner.alive()
    clock[0] += HEALTHY_S  # it ran well for a while
    u.check_children()
    assert learner.restarts == 0
    for _ in range(2):  # so two more deaths are restarted again
        learner = _die_and_restart(u, clock, "learner")
        assert learner.alive()
    # but a service that keeps dying uses its budget up
    learner = _die_and_restart(u, clock, "learner")
    assert not learner.alive() and learner.restarts == 2


def test_a_full_disk_for_the_pid_file_does_not_stop_the_rig(tmp_path, monkeypatch, capsys):
    clock = [1000.0]
    u = _up(tmp_path, monkeypatch, clock)
    real = launcher.rundir.atomic_write

    def full(path, data):
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    monkeypatch.setattr(launcher.rundir, "atomic_write", full)
    learner = _die_and_restart(u, clock, "learner")  # a restart writes the pid file
    assert learner.alive() and u._pidfile_due
    assert "cannot write" in capsys.readouterr().out
    monkeypatch.setattr(launcher.rundir, "atomic_write", real)
    clock[0] += 10.0
    u.check_children()
    assert not u._pidfile_due
    assert json.loads(u.pidfile.read_text())["children"]["learner"] == learner.proc.pid


def test_a_router_that_dies_is_started_again_not_the_end_of_the_rig(tmp_path, monkeypatch):
    clock = [1000.0]
    u = _up(tmp_path, monkeypatch, clock)
    others = {s.name: s.proc.pid for s in u.services if s.name != "router"}
    router = _die_and_restart(u, clock, "router")
    assert router.alive() and router.restarts == 1
    assert {s.name: s.proc.pid for s in u.services if s.name != "router"} == others  # nothing else restarted


def test_the_services_outside_the_control_loop_start_niced_and_record_1_keeps_jpeg_frames_at_10_hz(tmp_path):
    import pytest

    from services.launcher.service import UpError, plan_services, recorder_service

    _, o = parse_args([f"runs={tmp_path}"])
    svcs = {s.name: s for s in plan_services(o, tmp_path / "tty")}
    assert svcs["dashboard"].nice == 10
    assert all(svcs[n].nice == 0 for n in ("router", "sim", "perception", "actuation", "learner", "supervisor"))
    assert svcs["dashboard"].command()[:3] == ["nice", "-n", "10"] and svcs["learner"].command()[0] != "nice"
    rec = recorder_service(o, str(tmp_path / "run"))
    assert rec.nice == 10
    assert rec.args[rec.args.index("--frames") + 1] == "jpeg" and rec.args[rec.args.index("--frame-hz") + 1] == "10"
    _, o = parse_args([f"runs={tmp_path}", "side_nice=0", "record_frames=raw", "record_frame_hz=0"])
    assert all(s.nice == 0 for s in plan_services(o, tmp_path / "tty"))
    assert recorder_service(o, str(tmp_path)).command()[0] != "nice"
    for bad, key in (("side_nice=20", "side_nice"), ("record_frames=gif", "record_frames"),
                     ("record_frame_hz=-1", "record_frame_hz")):
        with pytest.raises(UpError, match=key):
            parse_args([bad])
