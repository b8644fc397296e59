"""The whole stack's deadlines under `just up`, from the run's own records, as one JSON object.

Starts `just up` (``python -m services.launcher``) on a free port with its own
runs directory, once per variant (``--variant`` sets the launcher's own
``key=value`` options, e.g. ``side_nice=0``; give several to compare them, in
turn, ``--rounds`` times), lets the default run pass ``--warmup`` steps (the
agent's build and K's sizing), then counts ``--steps`` control steps and reads
the learner's deadline misses from the run's ``learner.jsonl`` (the supervisor's
record of LearnerStats). Per variant and round: misses per 1,000 steps, the
plan's p50/p99 and K at the end, and every service's CPU (% of one core, user +
system from /proc) over the counted steps.

    .venv/bin/python bench/bench_up.py [--steps 2000] [--rounds 2] [--variant side_nice=0 --variant side_nice=10]

The CPU model and the load average before each round are printed alongside: on
a shared host the neighbours move the misses more than most variants do, so
compare variants of one run, alternated.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bench.procstat import cpu_model, cpu_s, free_port  # noqa: E402


def last_stats(path: Path) -> dict | None:
    """The newest whole LearnerStats row of a run's learner.jsonl."""
    if not path.exists():
        return None
    for line in reversed(path.read_text().splitlines()):
        try:
            return json.loads(line)
        except json.JSONDecodeError:
            continue
    return None


class JustUp:
    """`just up` (``python -m services.launcher``) on a free port with its own runs directory, as a context:
    every service stopped in order (its Ctrl-C) on the way out, killed if it does not stop."""

    def __init__(self, variant: list[str], timeout_s: float, dashboard_port: int | None = None):
        self.variant, self.timeout_s = variant, timeout_s
        self.dashboard_port = dashboard_port or free_port()

    def __enter__(self) -> JustUp:
        self.tmp = Path(tempfile.mkdtemp(prefix="softstewart-bench-up-"))
        runs = self.tmp / "runs"
        self.out = open(self.tmp / "up.out", "w")
        self.proc = subprocess.Popen([sys.executable, "-m", "services.launcher", f"listen=tcp/127.0.0.1:{free_port()}",
                                      f"runs={runs}", f"dashboard={self.dashboard_port}", *self.variant], cwd=REPO,
                                     stdout=self.out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                     start_new_session=True)
        try:
            self.deadline = time.monotonic() + self.timeout_s
            while "Ctrl-C" not in (self.tmp / "up.out").read_text():
                self._check("`just up` did not come up")
                time.sleep(0.5)
            self.kids: dict[str, int] = json.loads((runs / ".up" / "up.pid").read_text())["children"]
            self.run_dir = next(d for d in runs.iterdir() if d.name != ".up")
        except BaseException:
            self.__exit__()
            raise
        return self

    def _check(self, what: str) -> None:
        if self.proc.poll() is not None or time.monotonic() > self.deadline:
            raise RuntimeError(f"{what}: {(self.tmp / 'up.out').read_text()[-2000:]}")

    def wait_step(self, n: int) -> dict:
        """The run's LearnerStats once it is past step ``n``."""
        while (st := last_stats(self.run_dir / "learner.jsonl")) is None or st["step"] < n:
            self._check(f"the run did not reach step {n}")
            time.sleep(0.5)
        return st

    def cpu_s(self) -> dict[str, float]:
        return {n: cpu_s(p) for n, p in self.kids.items()}

    def __exit__(self, *exc) -> None:
        self.proc.send_signal(signal.SIGINT)  # `just up`'s Ctrl-C: every service stopped in order
        try:
            self.proc.wait(60)
        except subprocess.TimeoutExpired:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait(10)
        self.out.close()
        shutil.rmtree(self.tmp, ignore_errors=True)


def one(variant: list[str], steps: int, warmup: int, timeout_s: float) -> dict:
    load = os.getloadavg()[0]
    with JustUp(variant, timeout_s) as up:
        s0 = up.wait_step(warmup)
        c0, t0 = up.cpu_s(), time.monotonic()
        s1 = up.wait_step(s0["step"] + steps)
        dt = time.monotonic() - t0
        c1 = up.cpu_s()
        n = s1["step"] - s0["step"]
        return {
            "variant": " ".join(variant) or "defaults", "load_avg_1min_before": round(load, 1),
            "steps": n, "seconds": round(dt, 1),
            "deadline_misses": s1["deadline_misses"] - s0["deadline_misses"],
            "misses_per_1000_steps": round(1000 * (s1["deadline_misses"] - s0["deadline_misses"]) / max(n, 1), 1),
            "plan_ms_p50": round(s1["plan_ms_p50"], 1), "plan_ms_p99": round(s1["plan_ms_p99"], 1),
            # K as sized at the run's start (counting starts after it) and at the end (the deadline guard's)
            "samples_start": s0.get("samples"), "samples": s1.get("samples"), "precision": s1.get("precision"),
            "cpu_pct": {k: round(100 * (c1[k] - c0[k]) / dt, 1) for k in c1},
        }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=2000, help="control steps counted per variant and round")
    ap.add_argument("--warmup", type=int, default=60, help="steps of the run before counting starts")
    ap.add_argument("--rounds", type=int, default=1)
    ap.add_argument("--variant", action="append", default=None,
                    help="launcher options of one variant, space-separated (repeat to compare; default: none)")
    from bench import results

    results.add_record_option(ap)
    a = ap.parse_args(argv)
    machine_text = results.machine() if a.record else ""  # the load before the stack starts
    variants = [v.split() for v in (a.variant or [""])]
    rows = []
    for _ in range(a.rounds):
        for v in variants:
            rows.append(one(v, a.steps, a.warmup, timeout_s=300 + a.steps / 5))
    result = {"bench": "up", "cpu": cpu_model(), "cores": os.cpu_count(), "steps": a.steps,
              "rounds": a.rounds, "runs": rows}
    print(json.dumps(result))
    if a.record:
        record(a, sys.argv[1:] if argv is None else argv, result, machine_text)
    return 0


def record(a, argv: list[str], result: dict, machine_text: str) -> None:
    """The rounds as a record of the results page: misses, the plan's times and K, every service's CPU."""
    from bench import results

    names = sorted({n for r in result["runs"] for n in r["cpu_pct"]})
    cols = [["run", "`just up`"], ["load", "Load before (1 min)"], ["steps", "Steps"],
            ["misses", "Deadline misses per 1,000 steps"], ["p50", "Plan p50 (ms)"], ["p99", "Plan p99 (ms)"],
            ["k0", f"K at step {a.warmup}"], ["k", "K at the end"]] + [[n, f"{n} CPU (%)"] for n in names]
    rows = [{"run": r["variant"], "load": r["load_avg_1min_before"], "steps": r["steps"],
             "misses": r["misses_per_1000_steps"], "p50": r["plan_ms_p50"], "p99": r["plan_ms_p99"],
             "k0": r["samples_start"], "k": r["samples"], **{n: r["cpu_pct"].get(n, "—") for n in names}}
            for r in result["runs"]]
    setting = (f"`just up` with its defaults on a free port, {a.steps:,} control steps counted after the first "
               f"{a.warmup}, the misses from the supervisor's record of LearnerStats (`learner.jsonl`), "
               f"{a.rounds} round(s) per variant; CPU as % of one core over the counted steps.")
    results.record(a.record, f"`just up`'s deadlines over {a.steps:,} steps",
                   results.reproducible("python bench/bench_up.py", argv), [{"columns": cols, "rows": rows}],
                   machine_text=machine_text, order=720, setting=setting, data={"raw": result})


if __name__ == "__main__":
    sys.exit(main())
