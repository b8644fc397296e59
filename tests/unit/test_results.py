"""The results page: records in, Markdown out; benchmarks that record their figures."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
from typer.testing import CliRunner

from bench import results
from tests.procs import REPO


def test_the_committed_page_and_readme_table_are_what_the_records_generate():
    want = results.generated(results.RESULTS / "records", results.README)
    stale = [p.name for p, text in want.items() if not p.is_file() or p.read_text() != text]
    assert not stale, f"run python bench/results.py: {stale} out of date"
    page = (results.RESULTS / "results.md").read_text()
    readme = results.README.read_text()
    block = readme[readme.index(results.HEADLINE_START) : readme.index(results.HEADLINE_END)]
    rows = [line for line in block.splitlines() if line.startswith("| ") and "---" not in line]
    assert len(rows) >= 3 and all(r in page for r in rows)  # every headline figure is on the page
    for rec in json.loads((results.RESULTS / "results.json").read_text())["records"]:
        assert rec["commands"] and len(rec["commit"]) == 40 and rec["machine"], rec["id"]


def _rec(**over):
    return {
        "id": "x",
        "title": "X",
        "commands": ["python bench/bench_x.py"],
        "commit": "0" * 40,
        "machine": "a CPU",
        "date": "2026-01-01",
        "tables": [{"columns": [["algo", "Algorithm"], ["cm", "Error (cm)", ".2f"]],
                    "rows": [{"algo": "NN-MPPI", "cm": [1.7, 2.25]}, {"algo": "PD", "cm": None}]}],
        **over,
    }


def test_a_record_renders_its_figures_beside_its_command():
    page = results.render_page(results.load_records({"x.json": json.dumps(_rec(historical=True, source="a note"))}))
    assert "| NN-MPPI | 1.70 / 2.25 |" in page and "| PD |  |" in page
    assert "python bench/bench_x.py" in page and "`000000000000`" in page and "not re-run" in page


@pytest.mark.parametrize(
    "bad, key",
    [
        ({"commands": []}, "commands"),
        ({"id": "Bad Id"}, "id"),
        ({"tables": [{"columns": [["a", "A"]], "rows": [{"b": 1}]}]}, "not in its columns"),
        ({"headline": 3}, "headline"),
    ],
)
def test_a_bad_record_names_what_is_wrong(bad, key):
    with pytest.raises(results.ResultsError, match=key):
        results.load_records({"x.json": json.dumps(_rec(**bad))})
    rec = _rec()
    del rec["machine"]
    with pytest.raises(results.ResultsError, match="x.json: missing key 'machine'"):
        results.load_records({"x.json": json.dumps(rec)})


def test_the_recorded_command_holds_no_path_of_this_machine(tmp_path):
    cfg = tmp_path / "v.toml"
    cfg.write_text("[learner]\nnoise_std = 0.4\n")
    lines = results.reproducible(
        "python bench/bench_learning.py",
        ["--algos", "mppi", "--out", str(tmp_path / "o"), "--config", str(cfg), "--record=r", "--seeds", "0"],
    )
    assert lines == [
        "cat > variant.toml <<'EOF'\n[learner]\nnoise_std = 0.4\nEOF",
        "python bench/bench_learning.py --algos mppi --config variant.toml --seeds 0",
    ]


def test_bench_learning_records_its_figures_on_the_page(tmp_path):
    env = {**os.environ, results.RESULTS_ENV: str(tmp_path)}
    cmd = [sys.executable, "bench/bench_learning.py", "--algos", "pd", "--seeds", "0,1", "--steps", "10",
           "--eval-steps", "2", "--out", str(tmp_path / "runs"), "--record", "pd-smoke"]
    r = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    rec = json.loads((tmp_path / "records" / "pd-smoke.json").read_text())
    row = rec["tables"][0]["rows"][0]
    assert row["algo"] == "pd" and row["mean_cm"] == round(100 * summary["per_algo"]["pd"]["mean_error_m"], 2)
    assert len(row["per_seed_cm"]) == 2
    assert rec["commands"] == ["python bench/bench_learning.py --algos pd --seeds 0,1 --steps 10 --eval-steps 2"]
    page = (tmp_path / "results.md").read_text()
    assert rec["commands"][0] in page and f"{row['mean_cm']:.2f}" in page


def test_bench_planner_records_its_figures(tmp_path, monkeypatch):
    from services.cli import app

    monkeypatch.setenv(results.RESULTS_ENV, str(tmp_path))
    res = CliRunner().invoke(app, ["bench", "planner", "--samples", "32", "--horizon", "6", "--iters", "2",
                                   "--no-realtime", "--no-profile", "--set", "learner.model_hidden=[16, 16]",
                                   "--record", "plan-smoke", "--json"])
    assert res.exit_code == 0, res.output
    out = json.loads(res.output)
    rec = json.loads((tmp_path / "records" / "plan-smoke.json").read_text())
    fp32 = rec["tables"][0]["rows"][0]
    assert fp32["device"].startswith("cpu, fp32, ") and fp32["median_ms"] == out["plans"]["fp32"]["plan_ms"]["median"]
    # the fraction is of the GEMM rate measured beside the plans, round by round
    paired = out["plans"]["fp32"]["paired"]
    assert fp32["roofline"] == paired["roofline_gflops_per_s_median"] and len(paired["per_round"]) == paired["rounds"]
    assert fp32["fraction"] == paired["fraction"] == sorted(paired["per_round"])[paired["rounds"] // 2]
    assert "--samples 32" in rec["commands"][-1] and "--record" not in rec["commands"][-1]
    assert "plan-smoke" in (tmp_path / "results.md").read_text()
    bad = CliRunner().invoke(app, ["bench", "planner", "--record", "Not An Id"])
    assert bad.exit_code == 2 and "--record" in bad.output


def test_a_records_commit_counts_changed_code_but_not_the_results_folders_own_files(tmp_path):
    if subprocess.run(["git", "--version"], capture_output=True).returncode != 0:
        pytest.skip("no git")

    def git(*a):
        subprocess.run(["git", *a], cwd=tmp_path, check=True, capture_output=True,
                       env={**os.environ, "GIT_AUTHOR_NAME": "t", "GIT_AUTHOR_EMAIL": "t@t",
                            "GIT_COMMITTER_NAME": "t", "GIT_COMMITTER_EMAIL": "t@t"})

    (tmp_path / "docs" / "results").mkdir(parents=True)
    (tmp_path / "docs" / "results" / "results.md").write_text("page\n")
    (tmp_path / "code.py").write_text("x = 1\n")
    (tmp_path / "README.md").write_text("headline\n")
    git("init", "-q")
    git("add", ".")
    git("commit", "-q", "-m", "c")
    clean = results.commit(tmp_path)
    assert len(clean) == 40
    (tmp_path / "docs" / "results" / "results.md").write_text("page, redrawn by a sweep\n")
    assert results.commit(tmp_path) == clean
    (tmp_path / "README.md").write_text("headline, regenerated from the records\n")
    assert results.commit(tmp_path) == clean
    (tmp_path / "code.py").write_text("x = 2\n")
    assert results.commit(tmp_path) == clean + "+dirty"


@pytest.mark.parametrize("bench", ["bench_up", "bench_chaos", "bench_perception", "bench_learning",
                                   "bench_dashboard"])
def test_every_bench_refuses_a_bad_record_name_before_it_measures(bench, tmp_path):
    r = subprocess.run([sys.executable, f"bench/{bench}.py", "--record", "Not An Id"], cwd=REPO, capture_output=True,
                       text=True, timeout=60, env={**os.environ, results.RESULTS_ENV: str(tmp_path)})
    assert r.returncode == 2, r.stderr
    assert "--record" in r.stderr and "lower-case letters" in r.stderr
    assert not list(tmp_path.iterdir())  # nothing written
