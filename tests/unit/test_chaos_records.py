"""The chaos bench's reading of a run's records: steps lost, duplicated and forged (pure)."""

from __future__ import annotations

from bench.bench_chaos import FORGED_ACTION, integrity, steps_lost_and_duplicated, table


def test_gaps_and_repeats_of_step_numbers_are_counted():
    assert steps_lost_and_duplicated([]) == (0, 0)
    assert steps_lost_and_duplicated([5, 6, 7, 8]) == (0, 0)
    assert steps_lost_and_duplicated([5, 6, 9, 10]) == (2, 0)  # 7 and 8 lost
    assert steps_lost_and_duplicated([5, 6, 6, 7, 7, 7]) == (0, 3)
    assert steps_lost_and_duplicated([3, 1, 2, 2, 6]) == (2, 1)  # out of order still counts by number


def test_integrity_reads_only_the_rows_from_the_kill_on_and_finds_the_forgers_rows():
    rows = [{"step": i, "action": [0.1, -0.2]} for i in range(10)]
    rows[7]["action"] = list(FORGED_ACTION)
    rows += [{"step": 8, "action": [0.0, 0.0]}, {"step": 12, "action": [0.0, 0.0]}]
    assert integrity(rows, 5) == {"steps_lost": 2, "steps_duplicated": 1, "forged_steps_accepted": 1,
                                  "copied_identity_steps_accepted": 0, "rows_checked": 7}
    assert integrity(rows, 100)["rows_checked"] == 0


def test_the_table_has_a_row_per_kill_with_the_services_growth_in_the_last_fuzz_round():
    kills = [{"service": "supervisor", "signal": "SIGKILL", "time_to_safe_plate_s": 0.05, "time_to_resume_s": 3.0,
              "steps_lost": 0, "steps_duplicated": 0, "forged_steps_accepted": 0},
             {"service": "launcher", "signal": "SIGTERM", "error": "x"}]
    rounds = [{"rss_mib_before": {"supervisor": 50.0}, "rss_mib_after": {"supervisor": 100.0}},
              {"rss_mib_before": {"supervisor": 100.0}, "rss_mib_after": {"supervisor": 101.0}}]
    t = table(kills, rounds, {"rss_growth_pct": {"supervisor": 0.5}})
    assert t[0]["rss_growth_pct_last_fuzz_round"] == 1.0 and t[0]["rss_growth_pct_soak"] == 0.5
    assert t[1]["rss_growth_pct_last_fuzz_round"] is None and t[1]["error"] == "x"
