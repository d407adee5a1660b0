"""Helpers of the sweep fault tests: a cheap objective that takes its time, and a driver that
runs a study in a process of its own (so that a test can kill or signal that process and its
workers by the pids it started).

    python tests/sweep_helpers.py RUNS STORAGE SLEEP_S [HEARTBEAT GRACE]

runs the 4-point grid study ``faults`` ($RWM_FAULTS_STUDY: another name) of plan.h x
rwm.lambda_enc with 2 workers and prints the result as one JSON line; the exit code is
``harness sweep``'s (0, 1, 130 or 143).
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path


class SleepyObjective:
    """Picklable objective that sleeps ``sleep_s`` and returns plan.h + lambda_enc; a point in
    ``fail`` raises instead."""

    uses_torch = False

    def __init__(self, study, sleep_s: float, fail: tuple = ()):
        self.study, self.sleep_s, self.fail = study, sleep_s, tuple(fail)

    def __call__(self, trial) -> float:
        p = self.study.suggest(trial)
        trial.set_user_attr("stage", {"label": "sleep", "kind": "sleep", "index": 0,
                                      "started": time.time()})
        time.sleep(self.sleep_s)
        if (p["plan.h"], p["rwm.lambda_enc"]) in self.fail:
            raise ValueError(f"point {p} fails on purpose")
        return float(p["plan.h"]) + float(p["rwm.lambda_enc"])


class Broken:
    """An objective that always raises (a bad config, say)."""

    uses_torch = False

    def __init__(self, study):
        self.study = study

    def __call__(self, trial) -> float:
        self.study.suggest(trial)
        raise RuntimeError("broken on purpose")


def grid_study(name: str = "faults"):
    from sweeps.studies import Study

    return Study(name, ("tworoom",), {"plan.h": [5, 10], "rwm.lambda_enc": [0.0, 1.0]})


def main(argv: list[str]) -> int:
    from harness.cli_sweep import exit_code
    from sweeps.run import run_sweep

    runs, storage, sleep_s = argv[0], argv[1], float(argv[2])
    heartbeat = (int(argv[3]), int(argv[4])) if len(argv) > 4 else None
    st = grid_study(os.environ.get("RWM_FAULTS_STUDY", "faults"))
    res = run_sweep(st, preset="smoke", runs=runs, storage=None if storage == "-" else storage,
                    workers=2, objective=SleepyObjective(st, sleep_s), heartbeat=heartbeat,
                    poll_s=0.5)
    code = exit_code(res)
    print(json.dumps({"complete": res.complete, "reasons": res.reasons, "code": code,
                      "exitcodes": res.exitcodes, "interrupted": res.interrupted,
                      "storage": res.storage, "key": res.key}), flush=True)
    return code


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from sweep_helpers import main as run  # the objective pickles as sweep_helpers.*

    sys.exit(run(sys.argv[1:]))
