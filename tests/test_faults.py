"""Faults lose nothing: exact resumes, sound checkpoints, a full disk, bad input of every kind,
kills, concurrent commands and SIGTERM.

The fast tests run in the default session. The ``faults``-marked ones start real ``harness``
commands (kill -9 at each stage, two commands at once, SIGTERM, a 5 MB tmpfs as the runs
folder) and are deselected by default: ``python -m pytest -m faults``. Processes are signalled
only through the process groups these tests start.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest
import torch
from typer.testing import CliRunner

from harness.cli import app

SMOKE = ("--preset", "smoke")
VOLATILE = ("wall_s", "plan_s", "date", "git_commit")
"""Result columns that differ between two runs of the same thing (timing, time of day; the
commit, when one lands between the two runs)."""


@pytest.fixture(autouse=True)
def _global_random_state_kept():
    """Resumed trainings restore random states from checkpoints: leave the others' as found."""
    import random

    import numpy as np

    saved = torch.get_rng_state(), np.random.get_state(), random.getstate()
    yield
    torch.set_rng_state(saved[0])
    np.random.set_state(saved[1])
    random.setstate(saved[2])


def harness(*args: str):
    return CliRunner().invoke(app, list(args))


def error_line(res) -> str:
    """The one error line of a failed command (exit 2, no traceback): asserted, returned."""
    assert res.exit_code == 2, res.output
    assert "Traceback" not in res.output, res.output
    errors = [ln for ln in res.output.splitlines() if ln.startswith("error: ")]
    assert len(errors) == 1, res.output
    return errors[0]


def weights(run: Path) -> dict:
    return torch.load(run / "model.ckpt", map_location="cpu", weights_only=False)["state_dict"]


def assert_same_weights(a: Path, b: Path) -> None:
    wa, wb = weights(a), weights(b)
    assert wa.keys() == wb.keys()
    for k in wa:
        assert torch.equal(wa[k], wb[k]), k


def rows(path: Path) -> pd.DataFrame:
    return pd.read_parquet(path).drop(columns=list(VOLATILE), errors="ignore")


def temporaries(root: Path) -> list[Path]:
    return [p for p in Path(root).rglob("*") if ".tmp" in p.name]


# --- exact resumes and sound checkpoints (in this process) ---------------------------------------
def _train(cfg, ds, out):
    from models.train import train

    return train("rwm", ds, out, model=cfg.model, section=cfg.rwm, train=cfg.train, seed=0)


@pytest.mark.parametrize("how", ["sigterm", "exception", "truncated"])
def test_a_resumed_run_is_the_uninterrupted_run(how, tmp_path, smoke_cfg, smoke_dataset,
                                                smoke_model, monkeypatch, capfd):
    """Stopped mid-epoch (SIGTERM at step 8 stops after step 9 with interrupted.ckpt; an
    exception inside step 8 leaves last.ckpt of step 6; a truncated interrupted.ckpt falls back
    to last.ckpt), the resumed run has the uninterrupted run's weights bit for bit, its whole
    metrics history and the wall time of both segments."""
    from envs.files import read_json
    from models.lit import RWMModule

    cfg, ds = smoke_cfg("tworoom"), smoke_dataset("tworoom")
    reference = smoke_model("tworoom", "rwm")
    real, sent = RWMModule.training_step, []

    def interrupted(self, batch, idx):
        if self.global_step == 8 and not sent:
            sent.append(1)
            if how == "exception":
                raise KeyboardInterrupt
            os.kill(os.getpid(), signal.SIGTERM)  # handled: stops at the end of the step
        return real(self, batch, idx)

    monkeypatch.setattr(RWMModule, "training_step", interrupted)
    out = tmp_path / "run"
    with pytest.raises(KeyboardInterrupt):
        _train(cfg, ds, out)
    ckpts = sorted(p.name for p in (out / "checkpoints").iterdir())
    assert ckpts == (["last.ckpt"] if how == "exception" else ["interrupted.ckpt", "last.ckpt"])
    assert not (out / "model.ckpt").exists()
    if how == "truncated":  # as a full disk or a kill leaves a checkpoint copied across devices
        ck = out / "checkpoints" / "interrupted.ckpt"
        ck.write_bytes(ck.read_bytes()[: ck.stat().st_size // 2])
    first_wall = read_json(out / "status.json")
    _train(cfg, ds, out)
    assert_same_weights(reference, out)
    assert pd.read_csv(out / "metrics.csv").equals(pd.read_csv(reference / "metrics.csv"))
    summ = read_json(out / "summary.json")
    resumed = {"sigterm": 9, "exception": 6, "truncated": 6}[how]
    assert summ["steps"] == 12 and summ["segments"] == 2 and summ["resumed_at_steps"] == [resumed]
    assert first_wall["state"] == "running" and summ["wall_s"] > 0
    if how == "truncated":
        assert (out / "checkpoints" / "interrupted.ckpt.corrupt").exists()
        assert "interrupted.ckpt: unreadable checkpoint" in capfd.readouterr().err


def test_the_model_is_the_final_step_when_val_every_does_not_divide_it(tmp_path, smoke_cfg,
                                                                      smoke_dataset):
    from envs.files import read_json

    cfg = smoke_cfg("tworoom", "train.max_steps=13", "train.val_every=6")
    out = _train(cfg, smoke_dataset("tworoom"), tmp_path / "run")
    ck = torch.load(out / "model.ckpt", map_location="cpu", weights_only=False)
    assert ck["global_step"] == 13 == read_json(out / "summary.json")["steps"]
    assert read_json(out / "status.json")["state"] == "done"
    assert not temporaries(out)


def test_a_truncated_model_checkpoint_is_one_line(tmp_path, smoke_model):
    from models.checkpoints import CheckpointError, load_module

    run = tmp_path / "run"
    shutil.copytree(smoke_model("tworoom", "rwm"), run)
    data = (run / "model.ckpt").read_bytes()
    (run / "model.ckpt").write_bytes(data[: len(data) - 1000])
    with pytest.raises(CheckpointError, match="model.ckpt: unreadable checkpoint.*delete"):
        load_module(run)


# --- a full disk (a fake one: writes fail with ENOSPC once its space is used up) -----------------
@pytest.fixture
def full_disk(monkeypatch):
    """``full_disk(free_bytes)``: every artifact write fails with ENOSPC once ``free_bytes``
    are written; ``full_disk(None)`` frees the space again."""
    import envs.files

    real = envs.files._write_file
    state = {"free": None}

    def write(f, data):
        n = memoryview(data).nbytes
        if state["free"] is not None:
            if n > state["free"]:
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
            state["free"] -= n
        real(f, data)

    monkeypatch.setattr(envs.files, "_write_file", write)

    def set_free(free_bytes):
        state["free"] = free_bytes

    return set_free


def test_a_full_disk_is_one_line_and_the_same_command_then_completes(tmp_path, full_disk,
                                                                     smoke_runs, smoke_model,
                                                                     smoke_cfg):
    """The disk fills during training (the first checkpoint does not fit): one line naming the
    file, no temporary files, nothing marked done; with space again the same command trains the
    model the uninterrupted run trained."""
    from harness.runs import dataset_dir, model_dir

    reference = smoke_model("tworoom", "rwm")
    cfg = smoke_cfg("tworoom")
    shutil.copytree(dataset_dir(cfg, smoke_runs), dataset_dir(cfg, tmp_path))
    cmd = ("train", "--env", "tworoom", *SMOKE, "--runs", str(tmp_path))
    full_disk(100_000)  # the config and status files fit, a checkpoint does not
    line = error_line(harness(*cmd))
    assert "no space left on device while writing" in line and str(tmp_path) in line
    assert "free some space" in line
    run = model_dir(cfg, "rwm", 0, tmp_path)
    assert not temporaries(tmp_path) and not (run / "model.ckpt").exists()
    full_disk(None)
    res = harness(*cmd)
    assert res.exit_code == 0, res.output
    assert_same_weights(reference, run)


# --- bad input: one line, exit 2, nothing done --------------------------------------------------
def _damage(runs: Path, what: str, smoke_runs: Path, smoke_cfg, smoke_model) -> None:
    """A runs folder with the smoke dataset and RWM model of tworoom, damaged as ``what``."""
    from harness.runs import dataset_dir, model_dir

    cfg = smoke_cfg("tworoom")
    smoke_model("tworoom", "rwm")
    data, run = dataset_dir(cfg, runs), model_dir(cfg, "rwm", 0, runs)
    shutil.copytree(dataset_dir(cfg, smoke_runs), data)
    shutil.copytree(model_dir(cfg, "rwm", 0, smoke_runs), run)
    shard = sorted(data.glob("shard-*.arrow"))[-1]
    if what == "shard_footer":  # same size, the last bytes (the Arrow footer) overwritten
        with open(shard, "r+b") as f:
            f.seek(-64, os.SEEK_END)
            f.write(b"\0" * 64)
    elif what == "manifest_keys":
        m = json.loads((data / "manifest.json").read_text())
        (data / "manifest.json").write_text(json.dumps({"env": m["env"], "shards": []}))
    elif what == "manifest_garbage":
        (data / "manifest.json").write_text("{ not json")
    elif what == "model_truncated":
        ck = run / "model.ckpt"
        ck.write_bytes(ck.read_bytes()[:4096])
    elif what == "model_garbage":
        (run / "model.ckpt").write_bytes(b"garbage" * 100)
    elif what == "run_config_garbage":
        (run / "config.json").write_text("[1, 2")


ARTIFACTS = {  # damage -> what the line names
    "shard_footer": "checksum mismatch",
    "manifest_keys": "the manifest lacks",
    "manifest_garbage": "unreadable manifest",
    "model_truncated": "model.ckpt: unreadable checkpoint",
    "model_garbage": "model.ckpt: unreadable checkpoint",
    "run_config_garbage": "config.json: missing or unreadable",
}

T = ("--env", "tworoom", *SMOKE)
BAD = [  # (command line, what the error line says); the runs folder is appended
    (("train", *T, "--set", "model.cnn_width=0"), "model.cnn_width"),
    (("train", *T, "--set", "model.latent_dim=0"), "model.latent_dim"),
    (("train", *T, "--set", "train.lr=-1"), "train.lr: input should be greater than 0"),
    (("train", *T, "--set", "train.lr=inf"), "train.lr: input should be a finite number"),
    (("train", *T, "--set", "train.lr=nan"), "train.lr: input should be a finite number"),
    (("train", *T, "--set", "rwm.lambda_enc=inf"), "rwm.lambda_enc"),
    (("train", *T, "--set", "train.max_steps=0"), "train.max_steps"),
    (("train", *T, "--set", "train.batch_size=1"), "train.batch_size"),
    (("train", *T, "--set", "train.precision=fp8"), "train.precision"),
    (("train", *T, "--set", "train.precision=64-true"), "train.precision"),
    (("train", *T, "--set", "train.val_frac=1"), "train.val_frac"),
    (("train", *T, "--set", "train.warmup_frac=2"), "train.warmup_frac"),
    (("train", *T, "--set", "train.val_every=0"), "train.val_every"),
    (("train", *T, "--set", "train.epochs=-1"), "train.epochs"),
    (("train", *T, "--set", "rwm.segment=20"), "rwm.segment=20 model steps"),
    (("train", *T, "--set", "rwm.segment_min=9"), "rwm.segment_min=9 must be at most"),
    (("train", *T, "--method", "gcidm", "--set", "gcidm.gcidm_max_horizon=13"),
     "gcidm.gcidm_max_horizon=13"),
    (("train", *T, "--set", "model.encoder=resnet"), "model.encoder"),
    (("train", *T, "--set", "model.encoder=vit_tiny"), "multiple of 14"),
    (("collect", *T, "--set", "data.episodes=0"), "data.episodes"),
    (("collect", *T, "--set", "data.resolution=8"), "data.resolution"),
    (("collect", *T, "--set", "data.resolution=100000"), "data.resolution"),
    (("collect", *T, "--set", "data.episodes=abc"), "expected int"),
    (("collect", *T, "--set", "data.supersample=2"), "data.supersample"),
    (("collect", *T, "--set", "data.render_every=3"), "data.render_every=3 must divide"),
    (("collect", *T, "--set", "data.policy=oracle"), "unknown data.policy"),
    (("eval", *T, "--set", "eval.goal_offset=0"), "eval.goal_offset"),
    (("eval", *T, "--set", "eval.goal_offset=100"), "eval.goal_offset=100 does not fit"),
    (("eval", *T, "--set", "eval.start_split=heldout"), "train.heldout_frac > 0"),
    (("eval", *T, "--set", "eval.start_split=nowhere"), "eval.start_split"),
    (("eval", *T, "--set", "eval.eval_seeds=-1"), "eval.eval_seeds"),
    (("eval", *T, "--set", "eval.num_envs=0"), "eval.num_envs"),
    (("eval", *T, "--method", "lewm", "--set", "plan.cem_topk=50"), "plan.cem_topk=50"),
    (("eval", *T, "--set", "plan.h=0"), "plan.h"),
    (("probe", *T, "--set", "probe.lr=0"), "probe.lr"),
    (("probe", *T, "--set", "data.episodes=1"), "probes need data.episodes >= 2"),
    (("train", *T, "--set", "train.lr"), "expected section.field=value"),
    (("train", *T, "--set", "lr=1"), "expected section.field"),
    (("train", *T, "--set", "train.nope=1"), "unknown key 'train.nope'"),
    (("train", *T, "--seed", "-1"), "--seed must be >= 0"),
    (("train", *T, "--seed", "abc"), "Invalid value for '--seed'"),
    (("eval", *T, "--seed", "-3"), "--seed must be >= 0"),
    (("run", "table1", *SMOKE, "--workers", "0"), "--workers must be >= 1"),
    (("run", "table1", *SMOKE, "--workers", "two"), "Invalid value for '--workers'"),
    (("run", "table1", *SMOKE, "--bogus"), "No such option"),
    (("frobnicate",), "No such command"),
    (("bench", "plan", "--device", "nope"), "--device"),
    (("bench", "plan", "--repeats", "0"), "--repeats must be >= 1"),
    (("bench", "collect", "--steps", "0"), "--steps must be >= 1"),
    (("bench", "train", "--threads", "-1"), "--threads must be >= 0"),
    (("bench", "train", "--method", "gcidm"), "gcidm trains on a finished lewm run"),
    (("bench", "train", "--method", "nope"), "unknown method 'nope'"),
    (("bench", "collect", "--env", "mars"), "unknown env 'mars'"),
    (("bench", "collect", "--resolution", "8"), "--resolution must be >= 16"),
    (("bench", "plan", "--env", "mars"), "unknown env 'mars'"),
    (("collect", *T, "--set", "data.episodes_per_shard=0"), "data.episodes_per_shard"),
    (("collect", *T, "--set", "data.seed=-1"), "data.seed"),
    (("collect", *T, "--set", "data.workers=0"), "data.workers"),
    (("collect", "--env", "pusht", *SMOKE, "--set", "data.policy=weak", "--set",
      "data.policy_scale=0"), "data.policy_scale"),
    (("collect", "--env", "cube", *SMOKE, "--set", "data.supersample=9"), "data.supersample"),
    (("collect", *T, "--preset", "huge"), "unknown preset 'huge'"),
    (("collect", "--env", "mars"), "unknown env 'mars'"),
    (("train", *T, "--set", "model.frame_skip=0"), "model.frame_skip"),
    (("train", *T, "--set", "model.latent_norm=foo"), "model.latent_norm"),
    (("train", *T, "--set", "rwm.segment=1"), "rwm.segment"),
    (("train", *T, "--set", "rwm.lambda_consist=-1"), "rwm.lambda_consist"),
    (("train", *T, "--set", "rwm.loss_int=maybe"), "expected bool"),
    (("train", *T, "--set", "rwm.loss_int=false", "--set", "rwm.loss_enc=false", "--set",
      "rwm.loss_consist=false"), "at least one RWM loss term"),
    (("train", *T, "--method", "lewm", "--set", "lewm.pred_dropout=1"), "lewm.pred_dropout"),
    (("train", *T, "--method", "lewm", "--set", "lewm.sigreg_dirs=0"), "lewm.sigreg_dirs"),
    (("train", *T, "--set", "train.weight_decay=-1"), "train.weight_decay"),
    (("train", *T, "--set", "train.heldout_frac=1"), "train.heldout_frac"),
    (("train", *T, "--set", "train.lr="), "train.lr"),
    (("train", *T, "--set", "train.lr=1e400"), "finite number"),
    (("train", *T, "--set", "data.resolution=33.5"), "expected int"),
    (("train", *T, "--method", "random"), "unknown method 'random'"),
    (("eval", *T, "--method", "nope"), "unknown method 'nope'"),
    (("eval", *T, "--method", "lewm", "--set", "plan.cem_samples=0"), "plan.cem_samples"),
    (("eval", *T, "--set", "eval.budget=0"), "eval.budget"),
    (("eval", *T, "--set", "eval.train_seeds="), "eval.train_seeds"),
    (("eval", *T, "--set", "eval.eval_seeds=a,b"), "eval.eval_seeds"),
    (("probe", *T, "--method", "gcidm"), "unknown method 'gcidm' for probes"),
    (("probe", *T, "--seed", "-1"), "--seed must be >= 0"),
    (("run", "table9"), "unknown experiment 'table9'"),
    (("run", "table1", *SMOKE, "--env", "mars"), "unknown env 'mars'"),
    (("run", "table3", *SMOKE, "--method", "lewm"), "unknown method 'lewm' for table3"),
    (("config", "--set", "model.encoder=resnet"), "model.encoder"),
]


@pytest.mark.parametrize("args,needle", BAD, ids=[" ".join(a[:1] + a[-1:]) for a, _ in BAD])
def test_bad_input_is_one_line_exit_2_and_nothing_done(args, needle, tmp_path):
    runs = tmp_path / "runs"
    no_runs = args[:2] == ("bench", "collect") or args[0] == "config"  # no --runs option
    res = harness(*args, *(() if no_runs else ("--runs", str(runs))))
    line = error_line(res)
    assert needle in line, line
    assert not any(runs.rglob("*.ckpt")) and not any(runs.rglob("manifest.json"))


@pytest.mark.parametrize("what", list(ARTIFACTS))
def test_a_damaged_artifact_is_one_line_naming_it(what, tmp_path, smoke_runs, smoke_cfg,
                                                  smoke_model):
    runs = tmp_path / "runs"
    _damage(runs, what, smoke_runs, smoke_cfg, smoke_model)
    line = error_line(harness("eval", *T, "--method", "rwm", "--runs", str(runs)))
    assert ARTIFACTS[what] in line and "delete" in line and str(runs) in line, line
    assert not (runs / "evals").exists() or not any((runs / "evals").rglob("status.json"))
    assert not any(runs.glob("results/*/meta.json"))


def test_a_bad_runs_folder_is_one_line(tmp_path):
    (tmp_path / "file").write_text("")
    for runs, needle in ((tmp_path / "file", "is a file"), (tmp_path / "file" / "sub",
                                                           "cannot create the runs folder")):
        line = error_line(harness("collect", *T, "--runs", str(runs)))
        assert needle in line, line
    if os.geteuid() != 0:  # root writes anywhere: the read-only case is a faults test
        ro = tmp_path / "ro"
        ro.mkdir(mode=0o555)
        assert "not writable" in error_line(harness("collect", *T, "--runs", str(ro)))


def test_report_on_a_missing_or_damaged_runs_folder_is_one_line(tmp_path):
    line = error_line(harness("report", "--runs", str(tmp_path / "nowhere")))
    assert "does not exist" in line
    folder = tmp_path / "runs" / "results" / "table1-smoke"
    folder.mkdir(parents=True)
    (folder / "meta.json").write_text("{ damaged")
    line = error_line(harness("report", "--runs", str(tmp_path / "runs")))
    assert "meta.json unreadable" in line and str(folder) in line
    assert not (tmp_path / "runs" / "report" / "index.html").exists()
    (folder / "meta.json").write_text(json.dumps({"schema_version": 1, "experiment": "table1",
                                                  "rows": "episodes.parquet"}))
    line = error_line(harness("report", "--runs", str(tmp_path / "runs")))
    assert "schema version 1; this report reads version 3" in line
    fixture = Path(__file__).parent / "fixtures" / "results" / "results" / "table1-smoke"
    (folder / "meta.json").write_text((fixture / "meta.json").read_text())  # a valid meta.json
    (folder / "episodes.parquet").write_bytes(b"PAR1 not really")
    line = error_line(harness("report", "--runs", str(tmp_path / "runs")))
    assert "episodes.parquet does not match the checksum in meta.json" in line
    assert line.endswith("rerun its experiment or delete the folder")


def test_evaluation_verifies_its_dataset_once(tmp_path, smoke_runs, smoke_cfg):
    """Opening a dataset hashes its shards once (remembered beside the manifest); a shard
    rewritten since is hashed again and a corruption found."""
    from envs.dataset import VERIFIED, DatasetError, TrajectoryDataset
    from harness.runs import dataset_dir

    src = dataset_dir(smoke_cfg("tworoom"), smoke_runs)
    TrajectoryDataset(src)  # collected by the session's fixtures
    data = tmp_path / "ds"
    shutil.copytree(src, data)
    TrajectoryDataset(data)
    stamps = json.loads((data / VERIFIED).read_text())
    assert len(stamps) == len(list(data.glob("shard-*.arrow")))
    shard = sorted(data.glob("shard-*.arrow"))[0]
    with open(shard, "r+b") as f:  # one byte in the middle, same size
        f.seek(shard.stat().st_size // 2)
        b = f.read(1)
        f.seek(-1, os.SEEK_CUR)
        f.write(bytes([b[0] ^ 0xFF]))
    with pytest.raises(DatasetError, match="checksum mismatch"):
        TrajectoryDataset(data)


# --- real commands: kill -9, two at once, SIGTERM, a tmpfs (marked faults) --------------------
def _start(*args: str, runs: Path, **kw) -> subprocess.Popen:
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    return subprocess.Popen([sys.executable, "-m", "harness.cli", *args, "--runs", str(runs)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                            start_new_session=True, cwd=Path(__file__).parent.parent, **kw)


def _finish(p: subprocess.Popen, timeout: float = 600) -> tuple[int, str]:
    out, err = p.communicate(timeout=timeout)
    return p.returncode, out + err


def _run(*args: str, runs: Path) -> str:
    rc, out = _finish(_start(*args, runs=runs))
    assert rc == 0, out
    return out


def _wait_for(p: subprocess.Popen, cond, timeout: float = 300) -> None:
    t0 = time.monotonic()
    while not cond():
        assert p.poll() is None, _finish(p)[1]
        assert time.monotonic() - t0 < timeout, "timed out"
        time.sleep(0.05)


def _group_gone(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return True
    return False


def _kill9(p: subprocess.Popen) -> None:
    """kill -9 the command and every process it started (its own process group)."""
    os.killpg(p.pid, signal.SIGKILL)
    p.communicate()
    for _ in range(100):
        if _group_gone(p.pid):
            return
        time.sleep(0.05)


COLLECT = ("--set", "data.episodes=6", "--set", "data.episodes_per_shard=1")
TRAIN = ("--set", "train.max_steps=40", "--set", "train.val_every=10", "--set", "train.threads=1")
EVAL = ("--set", "eval.eval_seeds=0,1,2")


def _dataset(runs: Path) -> Path:
    return next(p for p in (runs / "datasets").iterdir() if p.is_dir()
                and not p.name.endswith(".partial"))


def _model(runs: Path, method: str = "rwm") -> Path:
    return next(p for p in (runs / "models").iterdir() if p.is_dir() and f"-{method}-" in p.name)


def _results(runs: Path) -> pd.DataFrame:
    return rows(next((runs / "results").glob("*/episodes.parquet")))


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    """The runs of the kill tests, never interrupted."""
    runs = tmp_path_factory.mktemp("uninterrupted")
    _run("eval", *T, *COLLECT, *TRAIN, *EVAL, runs=runs)
    return runs


@pytest.mark.faults
@pytest.mark.parametrize("stage", ["collect", "train", "eval"])
def test_kill_9_at_each_stage_then_the_same_command_resumes_identically(stage, tmp_path,
                                                                        uninterrupted):
    runs = tmp_path / "runs"
    args = ("eval", *T, *COLLECT, *TRAIN, *EVAL)
    p = _start(*args, runs=runs)
    if stage == "collect":  # a shard written, others not yet
        _wait_for(p, lambda: any(runs.glob("datasets/*.partial/shard-00001.arrow")))
    elif stage == "train":  # a checkpoint written, training going on
        _wait_for(p, lambda: any(runs.glob("models/*/checkpoints/last.ckpt")))
    else:  # one eval seed written, the others not yet
        _wait_for(p, lambda: any(runs.glob("evals/*/seed0.parquet")))
    _kill9(p)
    _run(*args, runs=runs)
    ref = uninterrupted
    assert (json.loads((_dataset(runs) / "manifest.json").read_text())["content_hash"]
            == json.loads((_dataset(ref) / "manifest.json").read_text())["content_hash"])
    assert_same_weights(_model(ref), _model(runs))
    pd.testing.assert_frame_equal(_results(ref), _results(runs))
    assert not temporaries(runs)


@pytest.mark.faults
def test_two_identical_runs_at_once_build_everything_once(tmp_path):
    runs = tmp_path / "runs"
    args = ("run", "table1", *SMOKE, "--env", "tworoom", "--method", "rwm", "--workers", "1")
    a = _start(*args, runs=runs)
    time.sleep(0.5)
    b = _start(*args, runs=runs)
    (ra, oa), (rb, ob) = _finish(a), _finish(b)
    assert ra == 0 and rb == 0, oa + ob
    assert "waiting for" in oa + ob and "Traceback" not in oa + ob
    summary = json.loads((_model(runs) / "summary.json").read_text())
    assert summary["segments"] == 1  # trained once, never twice
    results = list((runs / "results").glob("*/meta.json"))
    assert len(results) == 1 and not json.loads(results[0].read_text())["failures"]


@pytest.mark.faults
def test_two_trainings_of_one_model_at_once_train_it_once(tmp_path, smoke_runs, smoke_cfg,
                                                          smoke_dataset):
    from harness.runs import dataset_dir

    runs = tmp_path / "runs"
    cfg = smoke_cfg("tworoom")
    smoke_dataset("tworoom")
    shutil.copytree(dataset_dir(cfg, smoke_runs), dataset_dir(cfg, runs))
    a = _start("train", *T, *TRAIN, runs=runs)
    b = _start("train", *T, *TRAIN, runs=runs)
    (ra, oa), (rb, ob) = _finish(a), _finish(b)
    assert ra == 0 and rb == 0, oa + ob
    assert "waiting for" in oa + ob
    assert json.loads((_model(runs) / "summary.json").read_text())["segments"] == 1


@pytest.mark.faults
@pytest.mark.parametrize("to", ["command", "group"])
def test_sigterm_stops_a_run_and_its_workers_promptly_and_it_resumes(to, tmp_path,
                                                                     uninterrupted):
    """SIGTERM to the command only (a container runtime) or to its process group (timeout,
    Slurm): the workers stop within seconds, the training at the end of a step with a
    checkpoint; the same command then finishes with the uninterrupted run's results."""
    runs = tmp_path / "runs"
    args = ("run", "table1", *T, "--method", "rwm", *COLLECT, *TRAIN, *EVAL, "--workers", "2")
    p = _start(*args, runs=runs)
    _wait_for(p, lambda: any(runs.glob("models/*/checkpoints/last.ckpt")))
    t0 = time.monotonic()
    if to == "command":
        os.kill(p.pid, signal.SIGTERM)
    else:
        os.killpg(p.pid, signal.SIGTERM)
    rc, out = _finish(p, timeout=120)
    assert (any(runs.glob("models/*/checkpoints/interrupted.ckpt"))
            or any(runs.glob("models/*/model.ckpt"))), out  # stopped at a step's end
    assert rc == 128 + signal.SIGTERM, out
    print(f"stopped {time.monotonic() - t0:.1f} s after SIGTERM")
    assert time.monotonic() - t0 < 60, "not prompt"
    assert "Traceback" not in out and "interrupted" in out
    for _ in range(100):  # its workers are gone too
        if _group_gone(p.pid):
            break
        time.sleep(0.1)
    assert _group_gone(p.pid)
    assert not temporaries(runs)
    _run(*args, runs=runs)
    assert_same_weights(_model(uninterrupted), _model(runs))
    mine = _results(runs)
    pd.testing.assert_frame_equal(_results(uninterrupted),
                                  mine[mine.method == "rwm"].reset_index(drop=True))


def _mount_namespace_works() -> bool:
    try:
        return subprocess.run(["unshare", "-m", "sh", "-c", "mount -t tmpfs -o size=1m none "
                               "/mnt && umount /mnt"], capture_output=True,
                              timeout=30).returncode == 0
    except (OSError, subprocess.SubprocessError):
        return False


@pytest.mark.faults
@pytest.mark.parametrize("size", ["700k", "1500k"])  # full while collecting; while training
def test_a_real_full_disk_on_a_small_tmpfs(size, tmp_path, uninterrupted):
    """``harness eval`` with a small tmpfs as its runs folder (in a private mount namespace):
    one line, no temporary files; with the tmpfs grown to 64 MB the same command completes
    with the results of a run that never failed."""
    if not _mount_namespace_works():
        pytest.skip("no private mount namespaces here (unshare -m, mount -t tmpfs)")
    mnt, saved = tmp_path / "mnt", tmp_path / "saved"
    mnt.mkdir()
    cmd = " ".join([sys.executable, "-m", "harness.cli", "eval", *T, *COLLECT, *TRAIN, *EVAL,
                    "--runs", f"{mnt}/runs"])
    script = "\n".join([
        f"mount -t tmpfs -o size={size} none {mnt} || exit 99",
        f"{cmd} > {tmp_path}/first.txt 2>&1; echo $? > {tmp_path}/first.rc",
        f"find {mnt} -name '*.tmp*' > {tmp_path}/tmps.txt",
        f"mount -o remount,size=64m {mnt}",
        f"{cmd} > {tmp_path}/second.txt 2>&1; echo $? > {tmp_path}/second.rc",
        f"cp -r {mnt}/runs {saved}",
    ])
    env = dict(os.environ)
    subprocess.run(["unshare", "-m", "sh", "-c", script], env=env, timeout=900,
                   cwd=Path(__file__).parent.parent, check=True)
    first = (tmp_path / "first.txt").read_text()
    assert (tmp_path / "first.rc").read_text().strip() == "2", first
    errors = [ln for ln in first.splitlines() if ln.startswith("error: ")]
    assert len(errors) == 1 and "no space left on device while writing" in errors[0], first
    assert "Traceback" not in first
    assert (tmp_path / "tmps.txt").read_text().strip() == ""
    assert (tmp_path / "second.rc").read_text().strip() == "0", (tmp_path / "second.txt")
    assert_same_weights(_model(uninterrupted), _model(saved))
    pd.testing.assert_frame_equal(_results(uninterrupted), _results(saved))
