"""`softstewart sim run`: the baseline through the CLI, JSON figures, start spellings, clear errors."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from services.cli import app
from services.sim.run import parse_start
from shared.config import load_config

REPO = Path(__file__).resolve().parents[2]


def _run(*args):
    res = CliRunner().invoke(app, ["sim", "run", *args])
    return res.exit_code, res.output


def test_json_result_is_the_last_line_with_the_figures():
    code, out = _run(
        "--controller", "pd", "--setpoint", "0.08", "-0.05", "--seconds", "12", "--start", "corner", "--json"
    )
    assert code == 0, out
    result = json.loads(out.strip().splitlines()[-1])
    assert result["setpoint_m"] == [0.08, -0.05]
    assert result["start_m"][0] > 0.2 and result["steps"] == 120
    assert result["max_error_m"] > 0.1  # it started in the corner
    assert result["mean_error_m"] < 0.025


def test_start_as_two_numbers_including_negative_and_seed_changes_noise():
    code, out = _run("--start", "-0.05", "0.04", "--seconds", "3", "--seed", "4", "--json")
    assert code == 0, out
    a = json.loads(out.strip().splitlines()[-1])
    assert a["start_m"] == pytest.approx([-0.05, 0.04]) and a["seed"] == 4
    _, out = _run("--start", "-0.05", "0.04", "--seconds", "3", "--seed", "5", "--json")
    b = json.loads(out.strip().splitlines()[-1])
    assert a["mean_error_m"] != b["mean_error_m"]


def test_plain_output_is_one_readable_line():
    code, out = _run("--seconds", "2", "--start", "corner3")
    assert code == 0 and "mean error" in out and "cm" in out


@pytest.mark.parametrize(
    "args, message",
    [
        (["--controller", "sac"], "unknown controller 'sac'"),
        (["--start", "0.5", "0"], "not on the plate"),
        (["--start", "corner9"], "corner0 .. corner5"),
        (["--start", "left"], "two numbers"),
        (["--seconds", "0"], "seconds must be a positive"),
        (["--preset", "nope"], "unknown preset"),
        (["--fault", "melt"], "unknown fault"),
        (["--frobnicate"], "unexpected argument"),
    ],
)
def test_bad_input_is_one_error_line_and_exit_2(args, message):
    code, out = _run(*args)
    assert code == 2
    assert message in out and "Traceback" not in out


def test_malformed_config_file_is_a_clear_error(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[sim.puck]\nmu_static = -1\n")
    code, out = _run("--config", str(bad))
    assert code == 2 and "mu_static" in out and "Traceback" not in out
    broken = tmp_path / "broken.toml"
    broken.write_text("[sim\n")
    code, out = _run("--config", str(broken))
    assert code == 2 and "not valid TOML" in out


def test_parse_start_spellings():
    cfg = load_config()
    assert parse_start(["0.01,-0.02"], cfg) == (0.01, -0.02)
    x0, y0 = parse_start(["corner"], cfg)
    x3, y3 = parse_start(["corner3"], cfg)
    assert x0 == pytest.approx(-x3) and y0 == pytest.approx(0.0, abs=1e-12)


def test_the_installed_entry_point_runs():
    proc = subprocess.run(
        [sys.executable, "-m", "services.cli", "sim", "run", "--seconds", "1", "--json"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    assert "mean_error_m" in json.loads(proc.stdout.strip().splitlines()[-1])


def test_trace_file_has_one_row_per_step(tmp_path):
    out = tmp_path / "trace.csv"
    code, text = _run("--seconds", "2", "--start", "corner", "--trace", str(out))
    assert code == 0, text
    lines = out.read_text().splitlines()
    assert lines[0].startswith("t_s,x_m,y_m") and len(lines) == 1 + 20
    first = [float(v) for v in lines[1].split(",")]
    assert first[1] > 0.2  # the puck starts in the +x corner
    code, text = _run("--seconds", "1", "--trace", str(tmp_path / "no" / "dir.csv"))
    assert code == 2 and "cannot write the trace" in text
