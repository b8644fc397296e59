"""The planner benchmark's command and its FLOP count (figures themselves are not asserted: no timed tests)."""

import json
import os

from typer.testing import CliRunner

from bench.planner import plan_flops
from services.cli import app


def test_flop_count_of_the_papers_size():
    # per step and sample: 2·(9·200 + 200·200) per net; the value net's output 2·200, the dynamics' 2·200·7
    net = 2 * (9 * 200 + 200 * 200)
    value, dynamics = net + 2 * 200, net + 2 * 200 * 7
    assert plan_flops(4096, 20, (200, 200), with_states=True) == 4096 * 20 * (value + dynamics)
    # MPPI wants no states: the last step's dynamics (hidden layers and output) is not run
    assert plan_flops(4096, 20, (200, 200), with_states=False) == 4096 * (20 * value + 19 * dynamics)
    assert 13e9 < plan_flops(4096, 20, (200, 200), True) < 15e9  # ≈ 2 × the dynamics net's 7.2 GFLOP


def test_bench_planner_prints_json_with_the_figures():
    res = CliRunner().invoke(
        app,
        [
            "bench",
            "planner",
            "--algo",
            "maxdiff",
            "--samples",
            "64",
            "--horizon",
            "6",
            "--iters",
            "2",
            "--no-realtime",
            "--no-profile",
            "--json",
            "--set",
            "learner.model_hidden=[32, 32]",
        ],
    )
    assert res.exit_code == 0, res.output
    out = json.loads(res.output)
    assert out["algo"] == "maxdiff" and out["samples"] == 64
    fp32 = out["plans"]["fp32"]
    assert fp32["plan_ms"]["n"] == 2 and fp32["plan_ms"]["p99"] >= fp32["plan_ms"]["median"] > 0
    assert fp32["gflops_per_s"] > 0 and "rollout" in fp32["breakdown_ms"]
    assert "flop_formula" in out
    # the machine's own roofline, the planner's fraction of it, the CPU and the precision picked
    assert out["roofline"]["fp32_gflops_per_s"] > 0 and 0 < fp32["fraction_of_roofline"]
    assert out["cpu"]["model"] and "amx_bf16" in out["cpu"]["flags"]
    assert out["precision"]["requested"] == "auto" and out["precision"]["precision"] in out["plans"]
    # the kernels it planned on; where they are the fused ones, torch's ops beside them in the same run
    assert fp32["kernel"] == out["precision"]["kernel"] and fp32["kernel"] in ("torch", "fused-avx2", "fused-c")
    if fp32["kernel"] != "torch":
        assert out["plans"]["fp32-torch"]["kernel"] == "torch"
    # the preset's two workers: the same plans on one worker and one core, against one core's GEMM
    assert fp32["roofline_threads"] == 2
    one = out["plans"]["fp32-one-core"]
    assert one["roofline_threads"] == 1 and one["fraction_of_roofline"] > 0 and out["core_scaling"] > 0


def test_bench_planner_realtime_search_reports_k_max():
    res = CliRunner().invoke(
        app,
        [
            "bench",
            "planner",
            "--samples",
            "32",
            "--horizon",
            "4",
            "--iters",
            "2",
            "--no-profile",
            "--json",
            "--rate-hz",
            "0.5",
            "--k-min",
            "32",
            "--k-max",
            "96",
            "--set",
            "learner.model_hidden=[16, 16]",
            "--set",
            "learner.updates_per_step=1",
        ],
    )
    # a 2 s period is generous for tiny nets: every size passes, doubling ends on k_max itself
    assert res.exit_code == 0, res.output
    rt = json.loads(res.output)["realtime"]
    assert rt["k_max"] == 96 and [t["samples"] for t in rt["tried"]] == [32, 64, 96]


def test_bench_planner_bad_input_is_one_clear_line():
    res = CliRunner().invoke(app, ["bench", "planner", "--algo", "sac"])
    assert res.exit_code == 2
    assert "mppi or maxdiff" in res.output


def test_bench_planner_on_one_core_runs_every_thread_there_and_says_so():
    # in a child process: pinning the test process would slow the rest of the suite
    code = (
        "import json, os, sys, threading, time\n"
        "from typer.testing import CliRunner\n"
        "from services.cli import app\n"
        "t = threading.Thread(target=time.sleep, args=(30,), daemon=True); t.start()\n"
        "res = CliRunner().invoke(app, ['bench', 'planner', '--samples', '32', '--horizon', '6', '--iters', '2',"
        " '--no-realtime', '--no-profile', '--cores', '1', '--json', '--set', 'learner.model_hidden=[16, 16]'])\n"
        "masks = {tuple(sorted(os.sched_getaffinity(int(tid)))) for tid in os.listdir('/proc/self/task')}\n"
        "print(json.dumps({'code': res.exit_code, 'out': res.output, 'masks': sorted(masks)}))\n"
    )
    import subprocess
    import sys

    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    got = json.loads(proc.stdout.strip().splitlines()[-1])
    assert got["code"] == 0, got["out"]
    out = json.loads(got["out"])
    first = min(os.sched_getaffinity(0))
    # the thread started before the bench was pinned too, and torch planned on one thread
    assert got["masks"] == [[first]] and out["pinned_cores"] == [first] and out["torch_threads"] == 1
    bad = CliRunner().invoke(app, ["bench", "planner", "--cores", str(len(os.sched_getaffinity(0)) + 1)])
    assert bad.exit_code == 2 and "--cores must be 1 to" in bad.output
