"""`just up` (services/up.py) brings the simulated rig up with a run, and Ctrl-C / `down` bring it all down.

The recipe is exercised through its module (what `just up` runs), with a
private router port and runs directory so it cannot meet another instance.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from services.launcher.service import UpError, parse_args
from tests.procs import REPO, free_port

pytestmark = [pytest.mark.timeout(180)]


def test_options_are_checked():
    assert parse_args(["hw=1", "port=/dev/ttyUSB0", "camera=opencv:0"])[1]["camera"] == "opencv:0"
    assert parse_args(["down", "runs=x"])[0] == "down"
    for bad, msg in ((["hw=1"], "needs port"), (["colour=red"], "unknown option"), (["hw=2"], "0 or 1"),
                     (["oops"], "key=value")):
        with pytest.raises(UpError, match=msg):
            parse_args(bad)


def test_up_starts_from_the_one_default_preset_or_the_tasks():
    from shared.config import DEFAULT_PRESET

    assert parse_args([])[1]["preset"] == DEFAULT_PRESET
    assert parse_args(["task=arbitrary"])[1]["preset"] == "arbitrary"
    assert parse_args(["task=arbitrary", "preset=paper"])[1]["preset"] == "paper-arbitrary"
    assert parse_args(["preset=paper"])[1]["preset"] == "paper"


def test_the_lab_rig_runs_the_same_services_without_the_sim(tmp_path):
    from services.launcher.service import plan_services

    _, o = parse_args(["hw=1", "port=/dev/ttyUSB0", "camera=opencv:0"])
    svcs = {s.name: s.args for s in plan_services(o, tmp_path / "link")}
    assert list(svcs) == ["router", "perception", "actuation", "learner", "supervisor", "dashboard"]
    assert svcs["dashboard"][:5] == ["dashboard", "--port", "8765", "--host", "127.0.0.1"]
    assert svcs["actuation"][:3] == ["actuation", "--port", "/dev/ttyUSB0"] and "--sim-clock" not in svcs["actuation"]
    assert svcs["perception"][-4:] == ["--source", "opencv:0", "--publish-frames", "1"]
    assert "--lab" in svcs["supervisor"] and any("watched" in a and "sim" not in a for a in svcs["supervisor"])
    _, o = parse_args([])
    svcs = {s.name: s.args for s in plan_services(o, tmp_path / "link")}
    assert svcs["sim"][:4] == ["sim", "serve", "--servo-link", str(tmp_path / "link")]
    assert svcs["actuation"][2] == str(tmp_path / "link") and "--sim-clock" in svcs["actuation"]


def _gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    # a zombie child of ours counts as gone
    try:
        return open(f"/proc/{pid}/stat").read().split()[2] == "Z"
    except OSError:
        return True


@pytest.mark.parametrize("how", ["ctrl-c", "just down"])
def test_up_starts_the_stack_and_a_run_and_stopping_ends_everything_torque_off(tmp_path, how):
    from shared.bus import Subscriber, open_session, request
    from shared.priority import parse_autogroup
    from shared.topics import query_key

    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    runs = tmp_path / "runs"
    log = open(tmp_path / "up.out", "w")
    dash = free_port()
    extra = ["record=1"] if how == "ctrl-c" else []  # one of the two keeps an MCAP of its run
    up = subprocess.Popen([sys.executable, "-m", "services.launcher", f"listen={ep}", f"runs={runs}", "algo=pd",
                           "preset=center", f"dashboard={dash}", *extra], cwd=REPO, stdout=log,
                          stderr=subprocess.STDOUT, start_new_session=True)
    pidfile = runs / ".up" / "up.pid"
    children = {}
    try:
        deadline = time.monotonic() + 120
        out = ""
        while time.monotonic() < deadline and up.poll() is None:
            out = (tmp_path / "up.out").read_text()
            if "Ctrl-C" in out:
                break
            time.sleep(0.3)
        assert "Ctrl-C" in out and "started" in out, out
        children = json.loads(pidfile.read_text())["children"]
        assert set(children) == {"router", "sim", "perception", "actuation", "learner", "supervisor", "dashboard",
                                 *(["recorder"] if extra else [])}
        assert f"dashboard: http://127.0.0.1:{dash}/" in out, out
        # the services outside the control loop run below it: a page or a recording takes what it leaves
        base = os.getpriority(os.PRIO_PROCESS, children["learner"])
        for side in ("dashboard", *(["recorder"] if extra else [])):
            assert os.getpriority(os.PRIO_PROCESS, children[side]) == min(19, base + 10), side
        assert all(os.getpriority(os.PRIO_PROCESS, children[n]) == base for n in ("sim", "perception", "actuation"))
        # each service leads its own session: under autogroup scheduling its session's share follows its nice
        for side in ("dashboard", *(["recorder"] if extra else [])):
            group = Path(f"/proc/{children[side]}/autogroup")
            t_ag = time.monotonic() + 20
            while (group.exists() and parse_autogroup(group.read_text()) != min(19, base + 10)
                   and time.monotonic() < t_ag):
                time.sleep(0.2)
            assert not group.exists() or parse_autogroup(group.read_text()) == min(19, base + 10), side
        t_logs = time.monotonic() + 60  # the dashboard, niced, writes its first line when the rest leave it time
        while True:
            logs = subprocess.run([sys.executable, "-m", "services.cli", "logs", "--runs", str(runs), "-n", "50"],
                                  cwd=REPO, capture_output=True, text=True, timeout=30)
            if "dashboard  | " in logs.stdout or time.monotonic() > t_logs:
                break
            time.sleep(1.0)
        assert logs.returncode == 0 and "supervisor | " in logs.stdout and "dashboard  | " in logs.stdout, logs
        with open_session(connect=[ep]) as s:
            truth = Subscriber(s, "truth", "sim")
            t0 = time.monotonic()
            st = {}
            while time.monotonic() - t0 < 60:
                st = request(s, query_key("sim"), {"op": "status"})
                if st.get("step", 0) >= 5:
                    break
                time.sleep(0.3)
            assert st["state"] == "train" and st["step"] >= 5, st
            while truth.latest() is None and time.monotonic() - t0 < 60:  # the subscription is new: let it reach
                time.sleep(0.1)
            assert truth.latest() is not None and all(truth.latest().torque_on)
            run_dir = runs / st["run_id"]
            if how == "ctrl-c":
                # the declared restart policy: a learner that dies is started again and the run goes on
                os.kill(children["learner"], signal.SIGKILL)
                step = st["step"]
                while time.monotonic() - t0 < 90:
                    st = request(s, query_key("sim"), {"op": "status"})
                    if st["state"] == "train" and st["step"] > step + 5 and "restarting" in (
                        tmp_path / "up.out"
                    ).read_text():
                        break
                    time.sleep(0.3)
                assert st["step"] > step + 5, (tmp_path / "up.out").read_text()
                children = json.loads(pidfile.read_text())["children"]
            if how == "ctrl-c":
                up.send_signal(signal.SIGINT)
            else:
                down = subprocess.Popen([sys.executable, "-m", "services.launcher", "down", f"runs={runs}"], cwd=REPO,
                                        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
            seen_off = False
            while up.poll() is None and time.monotonic() - t0 < 120:
                m = truth.latest(max_age_s=0.5)
                seen_off |= m is not None and m.torque_on and not any(m.torque_on)
                time.sleep(0.02)
            truth.close()
        assert up.wait(30) == 0
        if how == "just down":
            assert down.wait(30) == 0 and "stopped" in down.stdout.read()
        assert seen_off, "the sim never saw the servos' torque off before it stopped"
        assert all(_gone(pid) for pid in children.values())
        assert not pidfile.exists()
        # a run ends only by `run stop`: stopping the stack interrupts it, for the next `up` to continue
        assert json.loads((run_dir / "run.json").read_text())["status"] == "interrupted"
        assert json.loads((run_dir / "events.jsonl").read_text().splitlines()[-1])["kind"] == "interrupted"
        assert "interrupted, not stopped" in (tmp_path / "up.out").read_text()
        assert (run_dir / "transitions.jsonl").read_text().count("\n") >= 5
        if extra:  # the run's recording was finished when `up` stopped
            from mcap.reader import make_reader

            with open(run_dir / "recording.mcap", "rb") as f:
                summary = make_reader(f).get_summary()
            counts = summary.statistics.channel_message_counts
            assert sum(counts.values()) > 100
            # its camera frames are JPEG images at record_frame_hz (10), not the sim's 60 raw frames a second
            frame_ch = next(c for c in summary.channels.values() if c.metadata["topic"] == "frame")
            assert summary.schemas[frame_ch.schema_id].name == "foxglove.CompressedImage"
            st_ = summary.statistics
            seconds = (st_.message_end_time - st_.message_start_time) / 1e9
            assert 0 < counts[frame_ch.id] <= 11 * seconds + 2, (counts[frame_ch.id], seconds)
        # `down` with nothing running says so
        p = subprocess.run([sys.executable, "-m", "services.launcher", "down", f"runs={runs}"], cwd=REPO,
                           capture_output=True, text=True, timeout=30)
        assert p.returncode == 0 and "nothing to stop" in p.stdout
    finally:
        if up.poll() is None:
            os.killpg(up.pid, signal.SIGKILL)
            up.wait(10)
        for pid in children.values():
            try:
                os.killpg(pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass
        log.close()
