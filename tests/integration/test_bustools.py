"""The bus tools against a real router: pub → echo, hz, and bad input."""

from __future__ import annotations

import json
from functools import partial

from tests.procs import run_cli

cli = partial(run_cli, timeout=30.0)


def test_topics_lists_every_schema_with_fields():
    out = cli("topics", "--json")
    assert out.returncode == 0, out.stderr
    table = json.loads(out.stdout)
    assert {"state", "command", "setpoint", "schedule", "fault", "telemetry", "frame"} <= set(table)
    assert "puck_xy_m" in table["state"]["fields"]
    assert all("seq" in t["fields"] and "stamp_ns" in t["fields"] for t in table.values())


def test_pub_echo_and_hz_round_trip(router, procs):
    # a publisher streams at 20 Hz; echo and hz join it whenever their subscriptions are up (no sleeps to tune)
    stream = procs.start(
        "pub",
        "command",
        '{"action": [0.25, -0.5]}',
        "--rate",
        "20",
        "--count",
        "0",
        "--connect",
        router,
        name="stream",
    )
    echo = cli("echo", "command", "--count", "3", "--timeout", "30", "--connect", router, timeout=40)
    assert echo.returncode == 0, echo.stderr + stream.output()
    lines = [json.loads(x) for x in echo.stdout.splitlines() if x.startswith("{")]
    assert len(lines) == 3
    assert lines[0]["action"] == [0.25, -0.5] and lines[0]["seq"] >= 1 and lines[0]["stamp_ns"] > 0
    assert lines[0]["seq"] < lines[1]["seq"] < lines[2]["seq"]

    hz = cli("hz", "command", "--seconds", "3", "--json", "--connect", router, timeout=40)
    stream.stop()
    assert hz.returncode == 0, hz.stderr
    res = json.loads([x for x in hz.stdout.splitlines() if x.startswith("{")][-1])
    assert res["topic"] == "command" and res["count"] >= 20
    assert 12 < res["hz"] < 28


def test_pub_rejects_a_message_that_does_not_fit_the_schema(router):
    out = cli("pub", "command", '{"action": "left"}', "--connect", router)
    assert out.returncode == 2
    assert "action" in out.stderr and "Traceback" not in out.stderr
    out = cli("pub", "nosuchtopic", "{}", "--connect", router)
    assert out.returncode == 2 and "unknown topic" in out.stderr


def test_tools_fail_fast_without_a_router():
    from tests.procs import free_port

    out = cli("hz", "state", "--seconds", "1", "--connect", f"tcp/127.0.0.1:{free_port()}", timeout=20)
    assert out.returncode == 2
    assert "cannot reach a zenoh router" in out.stderr and "Traceback" not in out.stderr
