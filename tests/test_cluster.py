"""``harness run --launcher``: each stage job as a submitit job, tested with submitit's local
executor (the cluster code path, as processes of this machine): the same rows as the local
pool, a rerun that submits nothing, and bad launcher options as one line with exit code 2."""

from __future__ import annotations

import sys
from importlib.util import find_spec

import pandas as pd
import pytest
from typer.testing import CliRunner

from harness.cli import app

RESTRICT = ("table1", "--preset", "smoke", "--env", "tworoom", "--method", "rwm")
VOLATILE = ["wall_s", "plan_s", "date", "git_commit"]
needs_submitit = pytest.mark.skipif(find_spec("submitit") is None,
                                    reason="the cluster extra (submitit) is not installed")


def harness(*args: str):
    return CliRunner().invoke(app, list(args))


def _rows(out: str) -> pd.DataFrame:
    path = out.split("results: ")[1].split(" (")[0]
    return pd.read_parquet(path).drop(columns=VOLATILE).sort_values(
        ["method", "eval_seed", "episode"]).reset_index(drop=True)


@needs_submitit
@pytest.mark.slow
def test_submitit_local_gives_the_local_launchers_rows_and_a_rerun_submits_nothing(tmp_path):
    """table1 at the smoke preset on TwoRoom (RWM and the two floors: 5 jobs) through
    submitit's local executor, and through the local pool in another runs folder: the same
    rows (about a minute: each job is a fresh interpreter)."""
    sub = harness("run", *RESTRICT, "--runs", str(tmp_path / "a"), "--launcher",
                  "submitit-local", "--workers", "2")
    assert sub.exit_code == 0, sub.output
    assert "5 job(s) to run through submitit-local" in sub.output
    for label in ("collect tworoom", "train tworoom rwm s0", "eval tworoom rwm s0",
                  "eval tworoom random s0", "eval tworoom noop s0"):
        assert f"submitted {label} (job " in sub.output and f"done {label} in " in sub.output
    out = sub.output
    # dependency order: the dataset before the training, the training before its evaluation
    assert out.index("done collect") < out.index("submitted train")
    assert out.index("done train") < out.index("submitted eval tworoom rwm")
    local = harness("run", *RESTRICT, "--runs", str(tmp_path / "b"), "--workers", "2")
    assert local.exit_code == 0, local.output
    pd.testing.assert_frame_equal(_rows(sub.output), _rows(local.output))
    again = harness("run", *RESTRICT, "--runs", str(tmp_path / "a"), "--launcher",
                    "submitit-local")
    assert again.exit_code == 0 and "submitted" not in again.output, again.output


def test_a_stage_job_reports_a_fatal_error_as_values(tmp_path):
    """The job function returns its outcome as plain values: a bad config is fatal (it stops
    the run), an ordinary error is a failed job."""
    from harness.cluster import stage_job
    from harness.config import make_config, to_dict

    cfg = to_dict(make_config("smoke", "tworoom"))
    res = stage_job("eval", cfg, "rwm", 0, str(tmp_path), 1)  # no dataset yet
    assert res["ok"] is False and not res["fatal"] and "MissingInput" in res["error"]
    res = stage_job("nope", cfg, "rwm", 0, str(tmp_path), 1)
    assert res["ok"] is False and "unknown stage" in res["error"]


@pytest.mark.parametrize("args,needle", [
    (["--launcher", "pbs"], "unknown --launcher 'pbs'; choose from local, slurm, submitit-local"),
    (["--partition", "gpu"], "--partition applies to --launcher slurm"),
    (["--gpus-per-job", "2"], "--gpus-per-job applies to --launcher slurm or submitit-local"),
    (["--launcher", "submitit-local", "--partition", "gpu"],
     "--partition applies to --launcher slurm"),
    (["--launcher", "submitit-local", "--timeout-min", "0"], "--timeout-min must be >= 1"),
    (["--launcher", "slurm"], "--launcher slurm"),  # no sbatch here (or no submitit)
])
def test_bad_launcher_options_are_one_line_exit_2(args, needle, tmp_path):
    res = harness("run", *RESTRICT, "--runs", str(tmp_path), *args)
    assert res.exit_code == 2, res.output
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: ") and needle in lines[0], lines
    assert not (tmp_path / "datasets").exists()


def test_slurm_without_submitit_names_the_extra(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "submitit", None)  # import submitit -> ImportError
    res = harness("run", *RESTRICT, "--runs", str(tmp_path), "--launcher", "slurm",
                  "--partition", "gpu")
    assert res.exit_code == 2, res.output
    assert res.output.startswith("error: --launcher slurm needs the submitit package")
    assert "pip install -e '.[cluster]'" in res.output and "Traceback" not in res.output


@needs_submitit
def test_local_executor_jobs_get_their_own_gpus(tmp_path):
    """With several GPUs visible (a fake list here), each job of submitit's local executor gets
    its own group, round-robin; one GPU or UUIDs: submitit's default. The executor takes them
    per job (nothing is submitted here)."""
    from harness.cluster import ClusterOptions, executor, job_gpus

    four = ["0", "1", "2", "3"]
    assert [job_gpus(four, 1, k) for k in range(5)] == [(0,), (1,), (2,), (3,), (0,)]
    assert [job_gpus(four, 2, k) for k in range(3)] == [(0, 1), (2, 3), (0, 1)]
    assert job_gpus(["5"], 1, 0) is None and job_gpus(four, 3, 0) is None
    assert job_gpus(["GPU-a", "GPU-b"], 1, 0) is None and job_gpus([], 0, 0) is None
    ex = executor(ClusterOptions("submitit-local", gpus_per_job=2), tmp_path)
    ex.update_parameters(visible_gpus=job_gpus(four, 2, 1))
    assert ex.parameters["visible_gpus"] == (2, 3) and ex.parameters["gpus_per_node"] == 2
