"""Planner benchmark as a script: the same as ``softstewart bench planner`` (arguments pass through).

    .venv/bin/python bench/bench_planner.py --algo mppi --samples 4096 --horizon 20 --json

Measured on the 2-core AMD EPYC dev machine (torch 2.13 CPU, MKL), shared with
other work (1-minute load 1.2-1.9 from other processes during these runs):

* 4096 × 20, NN-MPPI, ``--preset cpu`` (2 single-threaded workers, 1024-row
  chunks): median 187 ms, p99 200 ms, 74.4 GFLOP/s (13.9 GFLOP/plan: both nets).
  The same with torch's 2 OpenMP threads (``--preset center``): median 233 ms,
  59.9 GFLOP/s, and multi-second stalls under load. Of the plan, 187 ms is the
  rollout, 2.8 ms noise, 2.6 ms weights/softmax; of the rollout ~81 % is the two
  200×200 GEMMs per step (~43 GFLOP/s per core, the MKL peak here), then the
  k = 9 first layers (8 %), output layers (4 %), bias copies (3 %), ReLUs (3 %).
* Largest K holding 15 Hz (p99 plan ≤ 66.7 ms) with a training thread doing
  ``updates_per_step = 2`` per period: 512 in every run, up to 704 (MPPI) and
  832 (MaxDiff) in the best runs; 1024 with ``learner.train_nice = 10`` on an
  otherwise idle machine.
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.cli import app  # noqa: E402

if __name__ == "__main__":
    app(["bench", "planner", *sys.argv[1:]])
