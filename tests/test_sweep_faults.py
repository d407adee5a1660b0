"""Sweeps that finish or say why: dead workers (killed, zombies), failing trials, SIGTERM, and
many workers on a PostgreSQL study. Each test signals only processes it started (the driver in
``sweep_helpers.py``, ``harness sweep``) and their workers, by pid.

The tests marked ``faults`` train real (smoke) models or need a server: ``pytest -m faults``
(``.ci/run`` runs them, with a PostgreSQL server it starts).
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest
from sweep_helpers import SleepyObjective, grid_study

from sweeps.counts import params_key
from sweeps.liveness import _proc_stat, worker_alive, worker_identity
from sweeps.run import run_sweep
from sweeps.studies import Study

HELPER = Path(__file__).with_name("sweep_helpers.py")
ROOT = Path(__file__).resolve().parent.parent


# --- helpers -------------------------------------------------------------------------------------
def _zombie() -> subprocess.Popen:
    """A child that has exited and is not reaped yet (a zombie while the Popen is not waited)."""
    p = subprocess.Popen(["true"])
    for _ in range(500):
        st = _proc_stat(p.pid)
        if st and st[0] == "Z":
            return p
        time.sleep(0.01)
    raise AssertionError("the child did not become a zombie")


def _ident(pid: int) -> dict:
    st = _proc_stat(pid)
    return {"host": socket.gethostname(), "pid": pid, "start": st[1] if st else ""}


def _gone(pid: int) -> bool:
    st = _proc_stat(pid)
    return st is None or st[0] in ("Z", "X")


def _study(spec: str, key: str):
    import optuna

    from sweeps.storage import open_storage

    return optuna.load_study(study_name=key, storage=open_storage(spec))


def _wait_for(cond, timeout: float, what: str, proc: subprocess.Popen | None = None):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        got = cond()
        if got:
            return got
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"the sweep exited ({proc.returncode}) before {what}")
        time.sleep(0.2)
    raise AssertionError(f"timed out waiting for {what}")


def _running(spec: str, key: str, n: int, kind: str | None = None):
    """The RUNNING trials with a worker (and, if given, a stage of ``kind``), once there are n."""
    from optuna.trial import TrialState

    def cond():
        if "://" not in spec and not Path(spec).exists():
            return None
        try:
            trials = _study(spec, key).get_trials(states=(TrialState.RUNNING,))
        except KeyError:  # the study is not created yet
            return None
        trials = [t for t in trials if t.user_attrs.get("worker")
                  and (kind is None or (t.user_attrs.get("stage") or {}).get("kind") == kind)]
        return trials if len(trials) >= n else None

    return cond


def _points_once(trials, points) -> None:
    """Every grid point has exactly one COMPLETE trial."""
    from optuna.trial import TrialState

    done = [params_key(t.params) for t in trials if t.state == TrialState.COMPLETE]
    assert sorted(done) == sorted(params_key(p) for p in points), done


@contextlib.contextmanager
def _driver(tmp_path: Path, storage: str = "-", sleep_s: float = 2.0, heartbeat=None,
            name: str = "faults"):
    """The sweep driver in its own process; on the way out it and its workers are stopped."""
    args = [sys.executable, str(HELPER), str(tmp_path), storage, str(sleep_s)]
    if heartbeat:
        args += [str(x) for x in heartbeat]
    env = dict(os.environ, RWM_FAULTS_STUDY=name)
    log = open(tmp_path / f"driver-{time.monotonic_ns()}.log", "w")
    proc = subprocess.Popen(args, cwd=ROOT, stdout=subprocess.PIPE, stderr=log, text=True,
                            env=env)
    try:
        yield proc
    finally:
        if proc.poll() is None:
            proc.kill()  # its workers get SIGTERM from the kernel (they die with their parent)
        proc.wait()
        log.close()


def _result(proc: subprocess.Popen, timeout: float) -> dict:
    out, _ = proc.communicate(timeout=timeout)
    return json.loads(out.strip().splitlines()[-1])


def _rerun(tmp_path: Path):
    """The driver's study again, in this process."""
    st = grid_study()
    return run_sweep(st, preset="smoke", runs=tmp_path, workers=0,
                     objective=SleepyObjective(st, 0.0), poll_s=0.2)


def _journal(tmp_path: Path, name: str = "faults") -> tuple[str, str]:
    from sweeps.storage import journal_path

    key = f"{name}-smoke"
    return str(journal_path(tmp_path, key).resolve()), key


# --- liveness ------------------------------------------------------------------------------------
def test_a_zombie_worker_is_dead():
    p = _zombie()
    try:
        assert worker_alive(_ident(p.pid)) is False
    finally:
        p.wait()
    assert worker_alive(_ident(p.pid)) is False
    assert worker_alive(worker_identity()) is True
    assert worker_alive({**worker_identity(), "start": "1"}) is False  # the pid, reused
    assert worker_alive({**worker_identity(), "host": "elsewhere"}) is None


def test_rerun_takes_over_the_trials_of_zombie_workers(tmp_path):
    """The reported case: '1 complete, 2 running, target 3', both running trials owned by
    workers that had died but were still listed in /proc (zombies). The rerun finishes it."""
    st = Study("zombies", ("tworoom",), {"plan.h": [5, 10, 15], "rwm.lambda_enc": [0.0]})
    kw = dict(preset="smoke", runs=tmp_path, objective=SleepyObjective(st, 0.0), poll_s=0.2)
    res = run_sweep(st, n_trials=1, workers=0, **kw)
    assert res.complete
    study = _study(res.storage, res.key)
    zombies = [_zombie(), _zombie()]
    try:
        done = {params_key(t.params) for t in study.get_trials()}
        for p, z in zip([p for p in st.grid_points() if params_key(p) not in done], zombies):
            study.enqueue_trial(p)
            t = study.ask()
            st.suggest(t)
            t.set_user_attr("worker", _ident(z.pid))
        res = run_sweep(st, n_trials=3, workers=2, **kw)
    finally:
        for z in zombies:
            z.wait()
    assert res.complete and res.reasons == [] and res.recovery.stale == [1, 2]
    _points_once(res.study.get_trials(), st.grid_points())


def test_a_failing_trial_is_reported_then_retried(tmp_path):
    from harness.cli_sweep import exit_code

    st = grid_study()
    kw = dict(preset="smoke", runs=tmp_path, workers=0, poll_s=0.2)
    res = run_sweep(st, objective=SleepyObjective(st, 0.0, fail=((10, 1.0),)), **kw)
    assert not res.complete and res.interrupted is None
    assert any("fails on purpose" in r and "plan.h=10" in r for r in res.reasons), res.reasons
    assert exit_code(res) == 1
    res = run_sweep(st, objective=SleepyObjective(st, 0.0), **kw)  # the rerun retries the point
    assert res.complete and res.recovery.retried == [{"plan.h": 10, "rwm.lambda_enc": 1.0}]
    _points_once(res.study.get_trials(), st.grid_points())


def test_a_tpe_study_whose_trials_all_fail_ends(tmp_path):
    """TPE asks new trials while the target is not met; trials that fail with an error count
    against the budget of the run, so a broken objective ends it (exit 1) instead of looping."""
    from sweep_helpers import Broken

    from sweeps.studies import Range

    st = Study("broken", ("tworoom",), {"train.lr": Range(1e-4, 1e-3, log=True)})
    res = run_sweep(st, preset="smoke", runs=tmp_path, workers=2, n_trials=3, poll_s=0.2,
                    objective=Broken(st))
    assert not res.complete and len(res.study.get_trials()) == 3
    assert sum("broken on purpose" in r for r in res.reasons) == 3, res.reasons


# --- killed workers and SIGTERM (cheap objective, real processes) --------------------------------
def _kill_a_worker(tmp_path: Path, spec: str, key: str, **driver):
    """Run the driver's study, kill -9 one of its two workers mid-trial, and check that the
    other took over: the target is reached, every grid point once, the killed trial FAIL and
    its retry COMPLETE. Returns the trials."""
    from optuna.trial import TrialState

    with _driver(tmp_path, **driver) as proc:
        trials = _wait_for(_running(spec, key, 2), 60, "two running trials", proc)
        victim = min(trials, key=lambda t: t.number)
        os.kill(victim.user_attrs["worker"]["pid"], signal.SIGKILL)
        out = _result(proc, 180)
    assert out["code"] == 0 and out["complete"], out
    trials = _study(spec, key).get_trials()
    _points_once(trials, grid_study().grid_points())
    assert trials[victim.number].state == TrialState.FAIL
    retry = [t for t in trials if t.system_attrs.get("failed_trial") == victim.number]
    assert len(retry) == 1 and retry[0].state == TrialState.COMPLETE
    return trials


def test_kill_9_of_a_worker_mid_trial_then_rerun(tmp_path):
    spec, key = _journal(tmp_path)
    trials = _kill_a_worker(tmp_path, spec, key, sleep_s=1.5)
    again = _rerun(tmp_path)  # nothing left to do
    assert again.complete and again.recovery.todo == 0
    assert len(again.study.get_trials()) == len(trials)


def test_sigterm_stops_the_sweep_and_its_workers_promptly(tmp_path):
    spec, key = _journal(tmp_path)
    with _driver(tmp_path, sleep_s=120.0) as proc:
        trials = _wait_for(_running(spec, key, 2), 60, "two running trials", proc)
        pids = [t.user_attrs["worker"]["pid"] for t in trials]
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)  # to the sweep only, as a container runtime does
        out = _result(proc, 30)
        took = time.monotonic() - t0
    # well before the 120 s trial would end (a loose bound: a busy machine takes seconds)
    assert took < 45, took
    assert out["code"] == 143 and out["interrupted"] == signal.SIGTERM, out
    assert all(_gone(p) for p in pids)
    states = {t.number: t for t in _study(spec, key).get_trials()}
    assert all(states[t.number].state.name == "FAIL" and
               states[t.number].user_attrs.get("interrupted") for t in trials)
    again = _rerun(tmp_path)  # runs the interrupted points
    assert again.complete and len(again.recovery.retried) == 2
    _points_once(again.study.get_trials(), grid_study().grid_points())


# --- the real harness (smoke models) -------------------------------------------------------------
def _harness_sweep(tmp_path: Path, steps: int, log: str, **popen) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "harness.cli", "sweep", "--study", "h", "--preset", "smoke",
           "--env", "tworoom", "--set", f"train.max_steps={steps}", "--set",
           "train.val_every=50", "--set", "eval.episodes=2", "--workers", "2", "--runs",
           str(tmp_path)]
    out = open(tmp_path / log, "w")
    return subprocess.Popen(cmd, cwd=ROOT, stdout=out, stderr=subprocess.STDOUT,
                            **popen)


def _h_spec(tmp_path: Path) -> tuple[str, str]:
    """The journal and key of the one study under ``tmp_path`` (h-smoke-<hash of the --set>)."""
    from sweeps.storage import journal_path

    folders = list((tmp_path / "sweeps").glob("h-smoke-*"))
    assert len(folders) == 1, folders
    return str(journal_path(tmp_path, folders[0].name).resolve()), folders[0].name


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.kill()
    proc.wait()


@pytest.mark.faults
def test_harness_sweep_stops_on_sigterm_mid_training(tmp_path):
    """SIGTERM to ``harness sweep`` alone (a container runtime), then to its whole process group
    (``timeout``, Slurm): the command and both workers stop within seconds, the training saves
    a checkpoint, and the interrupted trials run again on the next command."""
    from optuna.trial import TrialState

    for attempt, to_group in enumerate((False, True)):
        proc = _harness_sweep(tmp_path, 100000, f"sweep{attempt}.log", start_new_session=True)
        try:
            _wait_for(lambda: list((tmp_path / "sweeps").glob("h-smoke-*/journal.log")), 120,
                      "the study", proc)
            spec, key = _h_spec(tmp_path)
            trials = _wait_for(_running(spec, key, 2, kind="train"), 240, "training", proc)
            pids = [t.user_attrs["worker"]["pid"] for t in trials]
            model = Path(trials[0].user_attrs["stage"]["folder"])
            _wait_for(lambda m=model: (m / "metrics.csv").exists(), 240, "training steps", proc)
            t0 = time.monotonic()
            if to_group:
                os.killpg(proc.pid, signal.SIGTERM)  # the session this test started
            else:
                proc.send_signal(signal.SIGTERM)
            code = proc.wait(timeout=60)
            took = time.monotonic() - t0
        finally:
            _stop(proc)
        assert code == 143, (code, (tmp_path / f"sweep{attempt}.log").read_text()[-3000:])
        assert took < 45, took  # at the end of the current step, not the training's end
        _wait_for(lambda ps=pids: all(_gone(p) for p in ps), 30, "the workers to be gone")
        assert (model / "checkpoints" / "interrupted.ckpt").exists() or \
            list((model / "checkpoints").glob("*.ckpt"))
        states = {t.number: t for t in _study(spec, key).get_trials()}
        assert all(states[t.number].state == TrialState.FAIL for t in trials)


@pytest.mark.faults
def test_harness_sweep_kill_9_of_a_training_worker_then_rerun(tmp_path):
    """kill -9 of the worker that trains the shared model: the other worker takes over (the
    training resumes from its checkpoint) and runs the lost point; a rerun has nothing left."""
    from optuna.trial import TrialState

    proc = _harness_sweep(tmp_path, 1500, "sweep.log")
    try:
        _wait_for(lambda: list((tmp_path / "sweeps").glob("h-smoke-*/journal.log")), 120,
                  "the study", proc)
        spec, key = _h_spec(tmp_path)
        trials = _wait_for(_running(spec, key, 1, kind="train"), 240, "training", proc)
        model = Path(trials[0].user_attrs["stage"]["folder"])
        _wait_for(lambda: (model / "metrics.csv").exists(), 240, "training steps", proc)
        status = json.loads((model / "status.json").read_text())
        owner = next(t for t in _study(spec, key).get_trials(states=(TrialState.RUNNING,))
                     if t.user_attrs["worker"]["pid"] == status.get("pid", -1)) \
            if "pid" in status else trials[0]
        os.kill(owner.user_attrs["worker"]["pid"], signal.SIGKILL)
        code = proc.wait(timeout=900)
    finally:
        _stop(proc)
    log = (tmp_path / "sweep.log").read_text()
    assert code == 0, log[-3000:]
    h = Study("h", ("tworoom",), {"plan.h": [5, 10, 15, 20, 25]})
    trials = _study(spec, key).get_trials()
    _points_once(trials, h.grid_points())
    assert trials[owner.number].state == TrialState.FAIL
    proc = _harness_sweep(tmp_path, 1500, "rerun.log")
    try:
        assert proc.wait(timeout=300) == 0
    finally:
        _stop(proc)
    assert len(_study(spec, key).get_trials()) == len(trials)


# --- PostgreSQL: Optuna's heartbeat and retry callback --------------------------------------------
def _pg_url() -> str:
    """A reachable PostgreSQL server: $RWM_TEST_PG_URL (``.ci/run`` starts one and sets it), or a
    server on this machine's default socket or 127.0.0.1:5432; else the test skips."""
    try:
        import psycopg2
    except ImportError:
        pytest.skip("psycopg2 is not installed (pip install -e '.[postgres]')")
    urls = [os.environ["RWM_TEST_PG_URL"]] if os.environ.get("RWM_TEST_PG_URL") else [
        "postgresql+psycopg2://postgres@/postgres?host=/var/run/postgresql",
        "postgresql+psycopg2://postgres@127.0.0.1:5432/postgres"]
    import sqlalchemy

    for url in urls:
        try:
            eng = sqlalchemy.create_engine(url, connect_args={"connect_timeout": 3})
            with eng.connect():
                pass
            eng.dispose()
            return url
        except (sqlalchemy.exc.SQLAlchemyError, psycopg2.Error):
            continue
    pytest.skip("no PostgreSQL server reachable (set RWM_TEST_PG_URL; bash .ci/run starts one)")


@pytest.mark.faults
def test_postgres_study_survives_a_killed_worker(tmp_path):
    """Two workers on a PostgreSQL study; one is killed mid-trial. Its heartbeat stops, Optuna
    marks the trial FAIL and queues it again (RetryHeartbeatStaleTrialCallback), the other
    worker runs it: the study finishes, no grid point lost and none run twice."""
    import optuna

    url = _pg_url()
    name = f"faults{uuid.uuid4().hex[:8]}"
    key = f"{name}-smoke"
    try:
        _kill_a_worker(tmp_path, url, key, storage=url, sleep_s=3.0, heartbeat=(1, 3),
                       name=name)
    finally:
        with contextlib.suppress(KeyError):
            optuna.delete_study(study_name=key, storage=url)
