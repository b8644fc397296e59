"""Child processes: stopping one the way every part of the project does (the launcher, sweeps, benchmarks, tests)."""

from __future__ import annotations

import os
import signal
import subprocess


def stop_process(proc: subprocess.Popen, timeout_s: float = 10.0, kill_wait_s: float = 5.0,
                 terminate: bool = True) -> int | None:
    """SIGTERM ``proc`` (a service checkpoints, actuation turns torque off), wait up to ``timeout_s``, then
    SIGKILL its process group (it was started in a session of its own) and wait ``kill_wait_s`` more;
    its exit code, None if even that did not end it.

    ``terminate=False``: it was sent its SIGTERM already, so only wait, then kill. A second SIGTERM is,
    to a ``train``, "stop now without a checkpoint"."""
    if proc.poll() is None:
        if terminate:
            proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            try:
                os.killpg(proc.pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):  # gone meanwhile
                pass
            try:
                proc.wait(timeout=kill_wait_s)
            except subprocess.TimeoutExpired:
                pass
    return proc.returncode
