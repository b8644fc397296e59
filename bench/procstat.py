"""What the benches read about the processes they start and the machine: CPU seconds from /proc, a free
TCP port, the CPU's model name; and pinning a bench to some of the machine's cores."""

from __future__ import annotations

import os
import platform
import socket
from pathlib import Path

TICK = os.sysconf("SC_CLK_TCK")


def cpu_model() -> str:
    """The CPU's model name with its family and model numbers: a VM's name ("AMD EPYC") alone does not
    tell a Zen 1 (family 23) from a Zen 3 (family 25), whose GEMM rates differ by half."""
    name, fam, model = platform.processor() or platform.machine(), None, None
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = (part.strip() for part in line.partition(":"))
            if key == "model name":
                name = value
            elif key == "cpu family":
                fam = value
            elif key == "model":
                model = value
            elif not line.strip():  # the first processor's block is enough
                break
    except OSError:
        pass
    return name + (f" (family {fam}, model {model})" if fam is not None and model is not None else "")


def pin_cores(n: int) -> list[int]:
    """Run this process, every thread it has and will start, on the first ``n`` cores it may use (to
    measure what part of a machine holds: a sweep's ``--jobs 2`` gives each run about one core)."""
    allowed = sorted(os.sched_getaffinity(0))
    if not 1 <= n <= len(allowed):
        raise ValueError(f"--cores must be 1 to {len(allowed)}, the cores this process may use (got {n})")
    cores = allowed[:n]
    for tid in os.listdir("/proc/self/task"):  # threads started before (torch's pool) keep their own mask
        try:
            os.sched_setaffinity(int(tid), cores)
        except OSError:  # a thread that ended meanwhile
            pass
    return cores


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def stat_fields(pid: int) -> list[str] | None:
    """The fields of /proc/PID/stat after the command name (None if the process is gone)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None


def fields_cpu_s(f: list[str]) -> float:
    """User + system CPU seconds in a process's ``stat_fields``."""
    return (int(f[11]) + int(f[12])) / TICK


def cpu_s(pid: int) -> float:
    """User + system CPU seconds of process ``pid`` so far (0 if it is gone)."""
    f = stat_fields(pid)
    return 0.0 if f is None else fields_cpu_s(f)
