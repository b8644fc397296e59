"""What the dashboard costs on the rig host, as one JSON object: its CPU with and without a page open,
and the learner's deadline misses in each case.

Starts `just up` (``python -m services.launcher``, every service as its own
process, the dashboard at ``side_nice``, the default run with K sized to this
machine; ``--up`` passes its own options) on a free port with its own runs
directory, lets the run pass its first plans and ``--warmup`` seconds uncounted,
then measures ``--seconds`` in each of three phases, ``--rounds`` times: no page
open; one headless Chromium page on the dashboard, the browser at the same
priority as the services; the same page in a browser at ``--browser-nice``, its
session's autogroup too (what the README tells a lab to do on a two-core rig host). Each round starts one phase
later in that order, so a drift over the run (the replay buffer growing, a
neighbour's load) falls on every phase alike. Both browsers stay up, on a blank
page, between their turns. Per phase:

* every service's CPU (user + system time from /proc, % of one core), the
  browser's by Chromium process type, and the page's main-thread time by kind
  (script, layout, style; Performance.getMetrics);
* the camera frames per second the page drew and the bytes it received;
* the learner's deadline misses per 1000 control steps, from the run's own record of
  LearnerStats (``learner.jsonl``).

    .venv/bin/python bench/bench_dashboard.py [--seconds 30] [--rounds 3] [--up 'side_nice=0']
        [--record NAME]

CPU and load average are printed alongside: on a shared host the neighbours
move the misses more than the page does, so compare the phases of one run.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bench import results  # noqa: E402
from bench.bench_up import JustUp, last_stats  # noqa: E402
from bench.procstat import cpu_model, fields_cpu_s, stat_fields  # noqa: E402


def browser_cpu_s(sid: int) -> dict[str, float]:
    """CPU seconds of the browser's processes in session ``sid``, by Chromium's process type."""
    out: dict[str, float] = {}
    for p in Path("/proc").iterdir():
        if not p.name.isdigit():
            continue
        f = stat_fields(int(p.name))
        if f is None or int(f[3]) != sid:
            continue
        try:
            cmd = (p / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        m = re.search(r"--type=(\S+)", cmd)  # Chromium rewrites its children's command lines: no NULs to split on
        kind = m.group(1) if m else "browser"
        kind = "gpu" if kind == "gpu-process" else kind
        out[kind] = out.get(kind, 0.0) + fields_cpu_s(f)
    return out


# the page's main thread (Performance.getMetrics, cumulative seconds): where the renderer's time goes
PAGE_METRICS = ("TaskDuration", "ScriptDuration", "LayoutDuration", "RecalcStyleDuration")


# phase name: which browser shows the page (None: none does), in the first round's order
PHASES: dict[str, int | None] = {"no_page": None, "one_page": 0, "one_page_niced_browser": 1}
PHASE_TITLES = {"no_page": "No page open", "one_page": "One page, browser at the services' priority",
                "one_page_niced_browser": "One page, browser niced"}


def record(a, argv: list[str], result: dict, machine_text: str) -> None:
    """The phases as a record of the results page: what the page costs and the control loop's misses beside it."""
    cols = [["phase", "Phase"], ["seconds", "Seconds"], ["dashboard", "Dashboard CPU (%)"],
            ["browser", "Browser CPU (%)"], ["learner", "Learner CPU (%)"], ["fps", "Page frames/s"],
            ["kbs", "Page kB/s"], ["steps", "Steps"], ["misses", "Deadline misses per 1,000 steps"],
            ["rounds", "Per round"]]
    rows = []
    for name, title in PHASE_TITLES.items():
        t = result[name]
        rows.append({"phase": title, "seconds": t["seconds"], "dashboard": t["dashboard_cpu_pct"],
                     "browser": t["browser_cpu_pct"], "learner": t["services_cpu_pct"].get("learner", "—"),
                     "fps": t["page_fps"], "kbs": t["page_kb_per_s"], "steps": t["steps"],
                     "misses": t["deadline_misses_per_1000_steps"],
                     "rounds": " / ".join(f"{m:g}" for m in t["deadline_misses_per_1000_steps_per_round"])})
    k = sorted({x for name in PHASES for x in result[name]["samples"]})
    setting = (f"`just up` ({a.up or 'its defaults'}; K {', '.join(map(str, k))}), its run past step 30 and "
               f"{a.warmup:g} s more uncounted, then {a.rounds} round(s) of three {a.seconds:g}-s phases, each round "
               f"starting one phase later; the dashboard at nice {result['dashboard_nice']}, the niced browser at "
               f"nice {a.browser_nice}; CPU as % of one core, the misses from the learner's LearnerStats.")
    results.record(a.record, "The dashboard's cost on the rig host, and the control loop beside it",
                   results.reproducible("python bench/bench_dashboard.py", argv), [{"columns": cols, "rows": rows}],
                   machine_text=machine_text, order=700, setting=setting, data={"raw": result})


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--up", default="", help="`just up`'s own key=value options, space-separated (default: none)")
    ap.add_argument("--rounds", type=int, default=3, help="alternations of no page / one page / one niced page")
    ap.add_argument("--warmup", type=float, default=30.0, help="seconds of the run before the first phase")
    ap.add_argument("--browser-nice", type=int, default=10, help="niceness of the second browser")
    results.add_record_option(ap)
    argv = sys.argv[1:]
    a = ap.parse_args(argv)
    machine_text = results.machine() if a.record else ""  # the load before the stack starts
    from services.launcher.service import DEFAULTS as UP_DEFAULTS
    from tests.browser import Browser, chromium

    if chromium() is None:  # not a failure of the code: `just bench` goes on to the next benchmark
        print(json.dumps({"bench": "dashboard", "skipped": "chromium is not installed (apt-get install chromium)"}))
        return 0
    up_opts = dict(o.split("=", 1) for o in a.up.split() if "=" in o)
    side_nice = int(up_opts.get("side_nice", UP_DEFAULTS["side_nice"]))
    browsers = []
    with JustUp(a.up.split(), timeout_s=300) as up:
        try:
            up.wait_step(30)  # past the agent's build, K's sizing and the run's first plans
            browsers.append(Browser())
            browsers.append(Browser(nice=a.browser_nice))
            pages = [b.open("about:blank") for b in browsers]
            for page in pages:
                page.call("Performance.enable")

            def metrics(page) -> dict[str, float]:
                got = {m["name"]: m["value"] for m in page.call("Performance.getMetrics")["metrics"]}
                return {k: got.get(k, 0.0) for k in PAGE_METRICS}

            def page_count(page, expr: str) -> float:
                return page.eval(f"window.dash ? ({expr} || 0) : 0")

            def phase(which: int | None) -> dict:
                """``which`` browser shows the page (None: no page)."""
                viewing = which is not None
                page, browser = (pages[which], browsers[which]) if viewing else (pages[0], browsers[0])
                if viewing:
                    page.call("Page.navigate", {"url": f"http://127.0.0.1:{up.dashboard_port}/"})
                    page.wait("window.dash && dash.frames > 5", 30, "the page's first frames")
                s0, c0, m0 = last_stats(up.run_dir / "learner.jsonl"), up.cpu_s(), metrics(page)
                b0 = {i: browser_cpu_s(b.proc.pid) for i, b in enumerate(browsers)}
                f0, w0 = page_count(page, "dash.frames"), page_count(page, "dash.bytes")
                t0 = time.monotonic()
                time.sleep(a.seconds)
                dt = time.monotonic() - t0
                s1, c1, m1 = last_stats(up.run_dir / "learner.jsonl"), up.cpu_s(), metrics(page)
                bcpu: dict[str, float] = {}
                for i, b in enumerate(browsers):
                    for k, v in browser_cpu_s(b.proc.pid).items():
                        bcpu[k] = bcpu.get(k, 0.0) + v - b0[i].get(k, 0.0)
                out = {"seconds": dt, "cpu_s": {n: c1[n] - c0[n] for n in c1}, "browser_cpu_s": bcpu,
                       "page_s": {k: m1[k] - m0[k] for k in PAGE_METRICS} if viewing else {},
                       "frames": (page_count(page, "dash.frames") - f0) if viewing else 0,
                       "ws_bytes": (page_count(page, "dash.bytes") - w0) if viewing else 0,
                       "steps": s1["step"] - s0["step"],
                       "misses": s1["deadline_misses"] - s0["deadline_misses"], "plan_ms_p99": s1["plan_ms_p99"],
                       "samples": s1.get("samples")}
                if viewing:
                    page.call("Page.navigate", {"url": "about:blank"})  # the websocket closes with the page
                    time.sleep(1.0)
                return out

            time.sleep(a.warmup)
            phases: dict[str, list[dict]] = {name: [] for name in PHASES}
            for r in range(a.rounds):
                for i in range(len(PHASES)):
                    name, which = list(PHASES.items())[(i + r) % len(PHASES)]
                    phases[name].append(phase(which))

        finally:
            for b in browsers:
                b.close()

    def total(ph: list[dict]) -> dict:
        t = sum(p["seconds"] for p in ph)
        steps = sum(p["steps"] for p in ph)

        def pct(key: str) -> dict[str, float]:
            names = sorted({n for p in ph for n in p[key]})
            return {n: round(100 * sum(p[key].get(n, 0.0) for p in ph) / t, 1) for n in names}

        svc = pct("cpu_s")
        br = pct("browser_cpu_s")
        return {
            "seconds": round(t, 1),
            "dashboard_cpu_pct": svc.get("dashboard", 0.0),
            "browser_cpu_pct": round(sum(br.values()), 1),
            "browser_cpu_pct_by_process": br,
            "services_cpu_pct": svc,
            "page_main_thread_pct": pct("page_s"),
            "page_fps": round(sum(p["frames"] for p in ph) / t, 1),
            "page_kb_per_s": round(sum(p["ws_bytes"] for p in ph) / t / 1e3, 1),
            "steps": steps,
            "deadline_misses_per_1000_steps": round(1000 * sum(p["misses"] for p in ph) / max(steps, 1), 1),
            "deadline_misses_per_1000_steps_per_round": [round(1000 * p["misses"] / max(p["steps"], 1), 1)
                                                         for p in ph],
            "plan_ms_p99_per_phase": [round(p["plan_ms_p99"], 1) for p in ph],
            "samples": sorted({p["samples"] for p in ph if p["samples"]}),
        }

    result = {
        "bench": "dashboard", "cpu": cpu_model(), "cores": os.cpu_count(), "load_avg": os.getloadavg(),
        "up": a.up or "defaults", "seconds_per_phase": a.seconds, "rounds": a.rounds,
        "warmup_s": a.warmup, "dashboard_nice": side_nice, "browser_nice": a.browser_nice,
        **{k: total(v) for k, v in phases.items()},
    }
    print(json.dumps(result))
    if a.record:
        record(a, argv, result, machine_text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
