"""The progress a sweep shows: trials done / running / target, each running trial's stage and
ETA, the best value; one line per update off a terminal."""

from __future__ import annotations

import time

from sweep_helpers import SleepyObjective, grid_study

from harness.cli_sweep import SweepView
from sweeps.progress import RunningTrial, Status, last_step, stage_fraction, trial_eta
from sweeps.run import run_sweep


def test_stage_progress_from_the_artifact_folder(tmp_path):
    assert last_step(tmp_path / "metrics.csv") is None
    (tmp_path / "metrics.csv").write_text("epoch,step,train/loss\n0,9,1.5\n0,19,1.2\n1,,\n")
    assert last_step(tmp_path / "metrics.csv") == 19
    assert stage_fraction({"kind": "train", "folder": str(tmp_path), "steps": 40}) == 19 / 40
    (tmp_path / "seed0.parquet").write_bytes(b"")
    assert stage_fraction({"kind": "eval", "folder": str(tmp_path), "seeds": 3}) == 1 / 3
    assert stage_fraction({"kind": "collect", "folder": str(tmp_path)}) is None


def test_trial_eta():
    now = 1000.0
    stage = {"kind": "train", "index": 1, "started": now - 30}
    kinds = ["collect", "train", "eval"]
    # a quarter of the training in 30 s: 90 s left, then an evaluation of typically 20 s
    assert trial_eta(stage, kinds, {"eval": 20.0}, 0.25, now) == (110.0, False)
    assert trial_eta(stage, kinds, {}, 0.25, now) == (90.0, True)  # at least
    assert trial_eta(stage, kinds, {"train": 50.0, "eval": 20.0}, None, now) == (40.0, False)
    assert trial_eta(stage, kinds, {}, None, now) == (None, False)


def _status(done=1, stage="train pusht rwm s0", best=(0, 62.5, {"plan.h": 5})):
    run = RunningTrial(3, {"plan.h": 10}, stage, 1, 3, 0.5, 12.0, 40.0, False, "h:1")
    return Status("h-quick", 5, done, done, 0, 0, 1, [run], best, 30.0, 95.0)


def test_view_prints_one_line_per_update_off_a_terminal(capsys):
    view = SweepView(live=False)
    with view:
        view(_status())
        view(_status())  # nothing changed: no line
        view(_status(stage="eval pusht rwm s0"))
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 2, lines
    assert lines[0].startswith("sweep h-quick: 1/5 done (1 complete, 0 pruned, 0 failed), "
                               "1 running, 1 waiting; best 62.5 (#0: plan.h=5); eta 1:35")
    assert "#3 train pusht rwm s0 [2/3] 50% eta 0:40 (plan.h=10)" in lines[0]
    assert "#3 eval pusht rwm s0" in lines[1]


def test_a_sweep_reports_its_progress(tmp_path):
    st = grid_study()
    seen = []
    t0 = time.monotonic()
    res = run_sweep(st, preset="smoke", runs=tmp_path, workers=2, poll_s=0.2,
                    objective=SleepyObjective(st, 0.6), progress=seen.append)
    assert res.complete and time.monotonic() - t0 < 60
    assert seen[-1].done == seen[-1].n_target == 4 and not seen[-1].running
    assert seen[-1].best[1] == 11.0 and seen[-1].best[2] == {"plan.h": 10, "rwm.lambda_enc": 1.0}
    running = [r for s in seen for r in s.running]
    assert running and {r.stage for r in running} <= {"sleep", "starting"}
    assert any(r.worker.split(":")[1] != "?" for r in running)  # (set just after the pop)
