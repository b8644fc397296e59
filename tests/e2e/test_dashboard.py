"""The dashboard page in headless Chromium against the running stack: it shows the run and pausing works.

Router, sim, perception, actuation, learner and supervisor run as separate
processes (as in test_system.py), with the dashboard beside them; a run is
started through the CLI. The page must draw camera frames with what perception
saw, grow the error plot as steps go by, and its Pause button, pressed with the
mouse, must pause the run as `softstewart run status` reports it.
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from pathlib import Path

import pytest

from tests.browser import Browser, chromium
from tests.procs import free_port, run_cli, wait_port

pytestmark = [
    pytest.mark.timeout(240),
    pytest.mark.skipif(chromium() is None, reason="chromium is not installed (Debian: apt-get install chromium)"),
]

# a screenshot of the page is written here (outside the repository), for people to look at
SCREENSHOT_DIR = Path(os.environ.get("SOFTSTEWART_SCREENSHOT_DIR", "") or tempfile.gettempdir())


def start_stack(procs, router, tmp_path, dash_port):
    link = tmp_path / "ttyDXL"
    sup_runs = f'supervisor.runs_dir="{tmp_path / "runs"}"'
    sim = procs.start("sim", "serve", "--servo-link", str(link), "--connect", router, "--start", "0.06", "-0.04",
                      name="sim")
    procs.start("perception", "--connect", router, name="perception")
    procs.start("supervisor", "--connect", router, "--set", sup_runs, name="supervisor")
    procs.start("learner", "--connect", router, "--set", sup_runs, name="learner")
    procs.start("dashboard", "--connect", router, "--port", str(dash_port), name="dashboard")
    sim.wait_for_path(link, 60, logs=procs.dump)
    procs.start("actuation", "--port", str(link), "--connect", router, "--sim-clock", name="actuation")


def run_status(router) -> dict:
    r = run_cli("run", "status", "--connect", router, "--json", timeout=30)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def test_the_page_shows_the_run_live_and_its_pause_button_pauses_it(router, procs, tmp_path):
    from shared.bus import alive_services, open_session

    port = free_port()
    start_stack(procs, router, tmp_path, port)
    with open_session(connect=[router]) as session:
        deadline = time.monotonic() + 90
        want = {"sim", "perception", "actuation", "learner", "supervisor", "dashboard"}
        while not want <= alive_services(session, "sim") and time.monotonic() < deadline:
            time.sleep(0.3)
        assert want <= alive_services(session, "sim"), procs.dump()
    assert wait_port(port, 10), procs.dump()
    start = run_cli("run", "start", "--algo", "pd", "--run-id", "dash", "--connect", router, "--json", timeout=60)
    assert start.returncode == 0, start.stderr + procs.dump()

    browser = Browser()
    try:
        page = browser.open(f"http://127.0.0.1:{port}/")
        page.wait("window.dash && dash.hello !== null", 20, "the page's websocket hello")
        # the camera view: frames arrive and perception's tags are drawn on them
        page.wait("dash.frames >= 5 && dash.frame.det && dash.frame.det.tag_ids.length === 2", 30,
                  "camera frames with both tags detected")
        f0, t0 = page.eval("dash.frames"), time.monotonic()
        cam0 = page.eval("document.getElementById('camera').toDataURL().length")
        # the error plot: points arrive as the run steps
        page.wait("dash.series.length >= 5", 60, "error points on the plot")
        n0 = page.eval("dash.series.length")
        plot0 = page.eval("document.getElementById('plot').toDataURL()")
        time.sleep(3.0)
        fps = (page.eval("dash.frames") - f0) / (time.monotonic() - t0)
        assert fps >= 3, f"the camera view updated at {fps:.1f} frames/s"
        assert page.eval("dash.series.length") > n0, "the error plot stopped growing"
        assert page.eval("document.getElementById('plot').toDataURL()") != plot0, "the error plot was not redrawn"
        assert cam0 > 10_000, "the camera canvas looks empty"
        snap = page.eval("dash.snap")
        assert snap["schedule"]["run_id"] == "dash" and snap["schedule"]["phase"] == "train"
        assert snap["health"]["perception"]["alive"] and snap["health"]["perception"]["rate_hz"] > 5
        errs = [p[1] for p in page.eval("dash.series") if p[1] is not None]
        assert errs and all(0 <= e < 40 for e in errs)  # centimetres on a plate of 24 cm radius

        # pause with the mouse: the run pauses, as the CLI sees it
        assert run_status(router)["state"] == "train"
        page.click("#btn-pause")
        rep = page.wait("dash.replies.find((r) => r.op === 'pause')", 10, "the supervisor's answer to pause")
        assert rep["ok"], rep
        assert run_status(router)["state"] == "paused"
        page.wait("dash.snap.schedule.phase === 'paused'", 10, "the page to show the pause")
        shot = SCREENSHOT_DIR / "softstewart-dashboard.png"
        page.screenshot(shot)
        print(json.dumps({"page_fps": round(fps, 1), "screenshot": str(shot)}))
        # a refused control is shown, not sent: an unknown fault never reaches the supervisor
        page.eval("document.getElementById('fault-kind').innerHTML = '<option>melt</option>'")
        page.click("#btn-fault")
        bad = page.wait("dash.replies.find((r) => r.op === 'fault')", 10, "the answer to a bad fault")
        assert not bad["ok"] and "unknown fault 'melt'" in bad["error"]
    finally:
        browser.close()
