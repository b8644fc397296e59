"""Across machines: the learner in its own network namespace reaches the rig only through the router.

Two network namespaces joined by a veth pair stand for two hosts: the rig's
side runs the router, the supervisor and a stand-in rig (tests/fake_rig.py);
the learner's side runs only the learner, pointed at the router's address on
the veth. Needs root and `ip netns` (skipped otherwise).
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

from shared.process import stop_process
from tests.procs import REPO

pytestmark = [pytest.mark.timeout(180)]


def _ip(*args, check=True):
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=10, check=check)


@pytest.fixture
def two_hosts():
    if os.geteuid() != 0 or shutil.which("ip") is None:
        pytest.skip("needs root and iproute2 for network namespaces")
    tag = f"{os.getpid() % 10000}"
    rig, lrn = f"ssrig{tag}", f"sslrn{tag}"
    subnet = 100 + os.getpid() % 100
    made = []
    try:
        for ns in (rig, lrn):
            r = _ip("netns", "add", ns, check=False)
            if r.returncode != 0:
                pytest.skip(f"cannot create a network namespace here: {r.stderr.strip()}")
            made.append(ns)
        _ip("link", "add", f"vr{tag}", "type", "veth", "peer", "name", f"vl{tag}")
        _ip("link", "set", f"vr{tag}", "netns", rig)
        _ip("link", "set", f"vl{tag}", "netns", lrn)
        for ns, dev, addr in ((rig, f"vr{tag}", f"10.77.{subnet}.1/24"), (lrn, f"vl{tag}", f"10.77.{subnet}.2/24")):
            _ip("-n", ns, "addr", "add", addr, "dev", dev)
            _ip("-n", ns, "link", "set", dev, "up")
            _ip("-n", ns, "link", "set", "lo", "up")
        yield {"rig": rig, "learner": lrn, "router_ip": f"10.77.{subnet}.1"}
    finally:
        for ns in made:
            _ip("netns", "del", ns, check=False)


class NsProcs:
    """Processes started inside a namespace, each in its own process group, all stopped at teardown."""

    def __init__(self):
        self.items = []

    def start(self, ns, *args, module="services.cli", name=""):
        log = tempfile.NamedTemporaryFile(prefix=f"softstewart-ns-{name}-", suffix=".log", delete=False)
        p = subprocess.Popen(["ip", "netns", "exec", ns, sys.executable, "-m", module, *args], cwd=REPO,
                             stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                             env={**os.environ, "PYTHONUNBUFFERED": "1"}, start_new_session=True)
        self.items.append((name, p, Path(log.name)))
        return p

    def dump(self):
        return "\n".join(f"===== {n} rc={p.poll()}\n{log.read_text()[-3000:]}" for n, p, log in self.items)

    def stop_all(self):
        for _, p, _ in reversed(self.items):
            stop_process(p, 10)


def _rpc(ns, ep, *args):
    p = subprocess.run(["ip", "netns", "exec", ns, sys.executable, "-m", "services.cli", *args, "--connect", ep,
                        "--json"], cwd=REPO, capture_output=True, text=True, timeout=60)
    return p


def test_learner_in_another_namespace_drives_the_run_through_the_router(two_hosts, tmp_path):
    ep = f"tcp/{two_hosts['router_ip']}:7447"
    runs = tmp_path / "runs"
    sup_runs = f'supervisor.runs_dir="{runs}"'
    ps = NsProcs()
    try:
        rig, lrn = two_hosts["rig"], two_hosts["learner"]
        ps.start(rig, "router", "--listen", ep, name="router")
        time.sleep(1.0)
        ps.start(rig, "supervisor", "--connect", ep, "--runs-dir", str(runs), name="supervisor")
        ps.start(rig, "--connect", ep, module="tests.fake_rig", name="fake_rig")
        # the learner's host has no router of its own: loopback there leads nowhere
        p = _rpc(lrn, "tcp/127.0.0.1:7447", "run", "status")
        assert p.returncode == 2 and "router" in p.stderr
        learner = ps.start(lrn, "learner", "--connect", ep, "--set", sup_runs, name="learner")
        p = subprocess.CompletedProcess([], 1)
        for _ in range(60):
            p = _rpc(lrn, ep, "run", "start", "--algo", "pd", "--run-id", "xhost", "--set", "task.train_steps=10000")
            if p.returncode == 0:
                break
            time.sleep(0.5)
        assert p.returncode == 0, p.stderr + ps.dump()
        deadline = time.monotonic() + 90
        st = {}
        while time.monotonic() < deadline:
            st = json.loads(_rpc(rig, ep, "run", "status").stdout)
            if st["step"] >= 20:
                break
            time.sleep(0.5)
        assert st["state"] == "train" and st["step"] >= 20, ps.dump()
        # the learner's host going away pauses the run on the rig's side
        os.killpg(learner.pid, signal.SIGKILL)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            st = json.loads(_rpc(rig, ep, "run", "status").stdout)
            if st["state"] == "paused":
                break
            time.sleep(0.2)
        assert st["state"] == "paused" and "service:learner" in st["paused_reasons"]
        rows = (runs / "xhost" / "transitions.jsonl").read_text().splitlines()
        assert len(rows) >= 19
    finally:
        ps.stop_all()
