"""`softstewart doctor` on broken set-ups (no port, wrong baud, no camera, no router) and on the simulated rig."""

from __future__ import annotations

import json
import re
import threading
import time

from services.sim import dynamixel_emu as dx
from tests.procs import free_port, run_cli


def _doctor(*args, timeout=120):
    p = run_cli("doctor", "--json", *args, timeout=timeout)
    checks = {c["name"]: c for c in map(json.loads, p.stdout.splitlines())}
    return p, checks


def test_a_broken_set_up_gets_a_failure_and_a_fix_for_each_part():
    p, c = _doctor("--port", "/dev/ttyNOPE", "--camera", "opencv:7", "--connect",
                   f"tcp/127.0.0.1:{free_port()}", "--skip", "torch")
    assert p.returncode == 1, p.stderr
    assert c["serial port"]["status"] == "FAIL" and "does not exist" in c["serial port"]["detail"]
    assert "actuation.port" in c["serial port"]["fix"]
    assert c["servos"]["status"] == "skip"
    assert c["router"]["status"] == "FAIL" and "softstewart router" in c["router"]["fix"]
    assert ".rs:" not in c["router"]["detail"]  # no Rust source path
    assert c["camera"]["status"] == "FAIL" and "camera.source" in c["camera"]["fix"]
    p, c = _doctor("--camera", "webcam", "--skip", "port,latency,servos,router,torch")
    assert c["camera"]["status"] == "FAIL" and "opencv:0" in c["camera"]["fix"]


def test_servos_at_another_baud_rate_are_found_and_the_fix_names_it(tmp_path):
    emu = dx.ServoBusEmulator(dx.IdealServos(), bauds=[3] * 6)  # the rig's 1 Mbps
    with dx.PtyLink(emu, link=tmp_path / "ttyDXL") as link:
        p, c = _doctor("--port", link.port, "--set", "actuation.baud=57600",
                       "--skip", "router,camera,calibration,tags,clocks,torch")
        assert p.returncode == 1
        assert c["serial port"]["status"] == "pass" and c["latency"]["status"] == "pass"
        s = c["servos"]
        assert s["status"] == "FAIL" and "answer at [1000000] baud" in s["detail"]
        assert "set-baud 57600 --baud 1000000" in s["fix"] and "actuation.baud = 1000000" in s["fix"]
        emu.servos[0].table[dx.ADDR_ID] = 9  # one servo answers as another ID
        p, c = _doctor("--port", link.port, "--skip", "router,camera,calibration,tags,clocks,torch")
        assert c["servos"]["status"] == "FAIL" and "[1]" in c["servos"]["detail"]


def test_the_simulated_rig_passes(router, procs, tmp_path):
    link = tmp_path / "ttyDXL"
    sim = procs.start("sim", "serve", "--servo-link", str(link), "--connect", router, name="sim")
    sim.wait_for_path(link, 30)
    p, c = _doctor("--port", str(link), "--connect", router, "--camera", "zenoh", "--seconds", "2")
    assert p.returncode == 0, p.stdout + p.stderr + sim.output()
    for name in ("serial port", "latency", "servos", "router", "torch"):
        assert c[name]["status"] == "pass", c[name]
    assert c["camera"]["status"] in ("pass", "warn") and "1280x720" in c["camera"]["detail"]  # warn: a slow host
    assert c["calibration"]["status"] == "warn"  # the sim's camera needs no calibration file
    assert c["tags, puck"]["status"] == "pass", c["tags, puck"]


def test_a_machine_whose_clock_is_off_is_named_with_the_fix():
    from services.doctor.checks import Context, check_clocks
    from shared import bus, schemas
    from shared.config import load_config

    ep = f"tcp/127.0.0.1:{free_port()}"
    cfg = load_config(overrides={"bus.connect": [ep]})
    results = {}
    with bus.open_session(mode="router", connect=(), listen=(ep,)), bus.open_session(connect=[ep]) as other:
        for skew_s in (0.0, -0.15):  # in step, and a machine 150 ms behind this one
            pub = bus.Publisher(other, "state", cfg.bus.rig, clock=lambda s=skew_s: time.time_ns() + int(s * 1e9))
            stop = threading.Event()

            def spam(pub=pub, stop=stop):
                while not stop.is_set():
                    pub.put(schemas.State())
                    stop.wait(0.02)

            th = threading.Thread(target=spam)
            th.start()
            ctx = Context(cfg, "", "zenoh")
            try:
                ctx.found["session"] = bus.open_session(connect=[ep])
                time.sleep(0.3)
                results[skew_s] = check_clocks(ctx, seconds=1.0)
            finally:
                stop.set()
                th.join()
                ctx.close()
                pub.close()
    assert results[0.0].status == "pass", results[0.0]
    bad = results[-0.15]
    # the offset it names is the skew plus the bus's own delivery time (a few ms on a busy host)
    behind = re.search(r"(\d+) ms behind", bad.detail)
    assert bad.status == "FAIL" and behind and 140 <= int(behind.group(1)) <= 180 and "chrony" in bad.fix, bad
