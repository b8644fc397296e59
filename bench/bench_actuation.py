"""Command-to-servo-write latency through Zenoh: publish a Command, time until the servos see the goal write.

The emulated servo bus (``services.sim.dynamixel_emu`` with its ideal servo
model) runs in this process on a pty; a router and the real actuation service
run as subprocesses, the service talking to the pty through dynamixel-sdk.
Each published command is matched to the first Goal Position write that
follows it. Prints one JSON object:

    .venv/bin/python bench/bench_actuation.py [--commands 300] [--rate 15]
"""

from __future__ import annotations

import argparse
import json
import os
import random
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from services.sim import dynamixel_emu as dx  # noqa: E402
from shared import schemas  # noqa: E402
from shared.bus import Publisher, open_session  # noqa: E402
from shared.process import stop_process  # noqa: E402


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start(*args: str, log) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "services.cli", *args],
        cwd=REPO,
        stdout=log,
        stderr=subprocess.STDOUT,
        stdin=subprocess.DEVNULL,
        start_new_session=True,
    )


def _pct(xs: list[float], q: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(round(q * (len(xs) - 1))))]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--commands", type=int, default=300)
    ap.add_argument("--rate", type=float, default=15.0, help="command rate, Hz")
    ap.add_argument("--seed", type=int, default=0)
    args, _ = ap.parse_known_args()  # `just bench ARGS` passes every bench the same arguments

    writes: list[float] = []
    lock = threading.Lock()

    def on_write(dxl_id: int, addr: int, data: bytes) -> None:
        if addr == dx.ADDR_GOAL_POSITION and dxl_id == 1:  # one per sync write (servo 1 comes first)
            with lock:
                writes.append(time.monotonic())

    emu = dx.ServoBusEmulator(dx.IdealServos(), on_write=on_write)
    tmp = Path(tempfile.mkdtemp(prefix="bench-actuation-"))
    link = dx.PtyLink(emu, link=tmp / "ttyDXL")
    port = _free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    log = open(tmp / "services.log", "w")
    procs = []
    result: dict = {"bench": "actuation_command_to_goal_write"}
    try:
        procs.append(_start("router", "--listen", endpoint, log=log))
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", port)) == 0:
                    break
            time.sleep(0.05)
        procs.append(_start("actuation", "--port", str(link.port), "--connect", endpoint, "-v", log=log))
        deadline = time.monotonic() + 30
        while not all(emu.torque_on()) and time.monotonic() < deadline:
            time.sleep(0.05)
        if not all(emu.torque_on()):
            raise RuntimeError(
                "actuation did not power the servos: " + (tmp / "services.log").read_text()[-2000:]
            )
        rng = random.Random(args.seed)
        with open_session(connect=[endpoint]) as session:
            pub = Publisher(session, "command", "sim")
            time.sleep(0.5)  # subscription propagation
            sent: list[float] = []
            period = 1.0 / args.rate
            next_t = time.monotonic()
            for _ in range(args.commands):
                next_t += period
                action = (rng.uniform(-1, 1), rng.uniform(-1, 1))
                t = time.monotonic()
                pub.put(schemas.Command(action=action, source="bench"))
                sent.append(t)
                time.sleep(max(0.0, next_t - time.monotonic()))
            time.sleep(0.1)
            pub.close()
        with lock:
            ws = list(writes)
        lat = []
        for i, t in enumerate(sent):
            t_next = sent[i + 1] if i + 1 < len(sent) else t + 1.0
            after = [w for w in ws if t < w < t_next]
            if after:
                lat.append((after[0] - t) * 1e3)
        result.update(
            commands=len(sent),
            matched=len(lat),
            rate_hz=args.rate,
            p50_ms=round(_pct(lat, 0.5), 3) if lat else None,
            p99_ms=round(_pct(lat, 0.99), 3) if lat else None,
            max_ms=round(max(lat), 3) if lat else None,
            mean_ms=round(sum(lat) / len(lat), 3) if lat else None,
            loadavg_1min=round(os.getloadavg()[0], 2),  # the latency is mostly scheduling on a busy host
            emulator_packets=emu.packets,
            emulator_bad_crc=emu.parser.bad_crc,
        )
    finally:
        for p in reversed(procs):
            stop_process(p, 5)
        link.close()
        log.close()
    print(json.dumps(result))
    return 0 if result.get("matched") else 1


if __name__ == "__main__":
    raise SystemExit(main())
