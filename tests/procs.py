"""Start and stop the project's processes in tests, for real, by their own handles.

``Proc`` runs ``python -m services.cli ...`` (the `softstewart` entry point) in
its own process group with output captured to a file; ``stop()`` sends SIGTERM,
waits, then SIGKILLs, so a test never leaves a process behind, even when it fails.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from shared.process import stop_process

REPO = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_port(port: int, timeout_s: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with socket.socket() as s:
            s.settimeout(0.2)
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return True
        time.sleep(0.05)
    return False


class Proc:
    def __init__(self, *args: str, env: dict | None = None, name: str | None = None):
        self.args = [sys.executable, "-m", "services.cli", *args]
        self.name = name or args[0]
        self.log = tempfile.NamedTemporaryFile(
            prefix=f"softstewart-{self.name}-", suffix=".log", delete=False
        )
        full_env = {**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})}
        self.p = subprocess.Popen(
            self.args,
            cwd=REPO,
            stdout=self.log,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            env=full_env,
            start_new_session=True,
        )

    @property
    def pid(self) -> int:
        return self.p.pid

    def alive(self) -> bool:
        return self.p.poll() is None

    def output(self) -> str:
        self.log.flush()
        return Path(self.log.name).read_text(errors="replace")

    def signal(self, sig: int) -> None:
        if self.alive():
            self.p.send_signal(sig)

    def wait(self, timeout_s: float) -> int | None:
        try:
            return self.p.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            return None

    def wait_for_path(self, path: Path, timeout_s: float, logs=None) -> None:
        """Wait until this process has made ``path`` (``sim serve``'s servo link, say); fail with its output
        (or ``logs()``) if it exits first or takes longer than ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while not path.exists() and time.monotonic() < deadline and self.alive():
            time.sleep(0.05)
        assert path.exists(), (logs or self.output)()

    def stop(self, timeout_s: float = 5.0) -> int | None:
        """SIGTERM, wait, then SIGKILL the whole process group. Returns the exit code."""
        if self.alive():
            stop_process(self.p, timeout_s, kill_wait_s=timeout_s)
        else:
            try:  # children left in the group
                os.killpg(self.p.pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass
        return self.p.returncode

    def __repr__(self) -> str:
        return f"Proc({' '.join(self.args[3:])}, pid={self.p.pid})"


class Procs:
    """A set of processes stopped in reverse start order."""

    def __init__(self) -> None:
        self.items: list[Proc] = []

    def start(self, *args: str, **kw) -> Proc:
        p = Proc(*args, **kw)
        self.items.append(p)
        return p

    def stop_all(self) -> None:
        for p in reversed(self.items):
            p.stop()

    def dump(self) -> str:
        return "\n".join(f"===== {p!r} rc={p.p.returncode}\n{p.output()[-4000:]}" for p in self.items)


def run_cli(*args: str, timeout: float = 60.0, env: dict | None = None) -> subprocess.CompletedProcess:
    """Run `softstewart ARGS...` to completion (captured text output), with a deadline; ``env`` adds variables."""
    return subprocess.run(
        [sys.executable, "-m", "services.cli", *args],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=timeout,
        env={**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})},
    )
