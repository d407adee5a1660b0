"""A stage process that dies (the OOM killer, kill -9, a segfault) fails its job only: one line
naming the stage, the signal and, for SIGKILL, the peak memory seen; the jobs that depend on it
are "dependency failed", the others go on in a fresh process; the same command resumes.

The fast tests run the scheduler's stage processes with a fake stage (``fake_stage`` below, sent
to them by reference as ``harness.scheduler._job_fn``); the ``faults`` one kills a real training
by the pid of its stage process."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from envs.procs import stop_processes, task, tree_rss
from harness import scheduler
from harness.scheduler import Job, died, run_jobs


def fake_stage(kind: str, cfg_dict: dict, method: str, seed: int, runs: str) -> float:
    """A stage job in a stage process: ``oom`` holds 200 MB for a while then is killed by its
    pid with SIGKILL, ``segv`` gets SIGSEGV, ``env`` fails with its CUDA_VISIBLE_DEVICES,
    ``sleep`` sleeps as a task (SIGTERM interrupts it), ``full`` is a full disk, the others write
    ``<kind>-<method>.done`` under ``runs``."""
    if method == "sleep":
        with task():
            (Path(runs) / "sleeping").write_text(str(os.getpid()))
            time.sleep(60)
    if method == "oom":
        hog = b"\x01" * (200 * 2**20)  # resident
        time.sleep(1.5)  # sampled by the parent meanwhile
        os.kill(os.getpid(), signal.SIGKILL)
        del hog
    if method == "segv":
        os.kill(os.getpid(), signal.SIGSEGV)
    if method == "full":
        t0 = time.monotonic()
        while not (Path(runs) / "sleeping").exists() and time.monotonic() - t0 < 30:
            time.sleep(0.05)  # while ``sleep`` runs
        from envs.files import DiskFull

        raise DiskFull(f"no space left on device while writing {runs}/x")
    if method == "env":
        time.sleep(0.5)
        raise RuntimeError(f"gpus={os.environ.get('CUDA_VISIBLE_DEVICES')}")
    time.sleep(0.2)
    (Path(runs) / f"{kind}-{method}.done").write_text(str(os.getpid()))
    return 0.0


@pytest.fixture
def fake(monkeypatch):
    monkeypatch.setattr(scheduler, "_job_fn", fake_stage)


def _jobs(cfg, runs: Path, *methods: str) -> list[Job]:
    data = Job("collect", cfg, runs / "data")
    jobs = [data]
    for m in methods:
        train = Job("train", cfg, runs / f"model-{m}", m, 0, (data.folder,))
        jobs += [train, Job("eval", cfg, runs / f"eval-{m}", m, 0, (data.folder, train.folder))]
    return jobs


def test_a_killed_stage_process_is_one_line_and_the_other_cells_go_on(fake, tmp_path,
                                                                      smoke_cfg, capsys):
    cfg = smoke_cfg("tworoom")
    failures = run_jobs(_jobs(cfg, tmp_path, "oom", "rwm", "segv"), tmp_path, workers=2)
    oom = failures.pop("train tworoom oom s0")
    assert re.fullmatch(r"the stage process was killed by SIGKILL \(signal 9\) - likely out of "
                        r"memory \(peak RSS \d+ MB of the process and its children\); run the "
                        r"same command again to resume it", oom), oom
    assert int(re.search(r"peak RSS (\d+) MB", oom)[1]) >= 200
    segv = failures.pop("train tworoom segv s0")
    assert segv.startswith("the stage process was killed by SIGSEGV (signal 11); run the same")
    assert failures == {"eval tworoom oom s0": "dependency failed",
                        "eval tworoom segv s0": "dependency failed"}
    for done in ("collect-", "train-rwm", "eval-rwm"):  # the other cell went on
        assert (tmp_path / f"{done}.done").exists(), done
    out = capsys.readouterr()
    lines = (out.out + out.err).splitlines()
    assert any(ln.endswith(f"train tworoom oom s0: {oom}") for ln in lines), lines  # one line
    assert "Traceback" not in out.out + out.err


def test_each_stage_process_gets_its_gpus_and_a_fresh_one_the_same(fake, tmp_path, smoke_cfg,
                                                                    monkeypatch):
    """The GPU slots of ``_gpu_slots`` (faked: two GPUs) go one per stage process, and the
    process that replaces a dead one gets the dead one's."""
    monkeypatch.setattr(scheduler, "_gpu_slots", lambda todo, workers: ["0", "1"])
    cfg = smoke_cfg("tworoom")
    data = Job("collect", cfg, tmp_path / "data")
    jobs = [data] + [Job("train", cfg, tmp_path / f"m{i}", m, i, (data.folder,))
                     for i, m in enumerate(["segv", "env", "env", "env"])]
    failures = run_jobs(jobs, tmp_path, workers=2)
    assert failures.pop("train tworoom segv s0").startswith("the stage process was killed by "
                                                            "SIGSEGV")
    assert len(failures) == 3
    assert set(failures.values()) == {"RuntimeError: gpus=0", "RuntimeError: gpus=1"}


def test_sigterm_stops_a_busy_stage_process_promptly(fake, tmp_path, smoke_cfg):
    """What Ctrl-C or SIGTERM to the command does to its stage processes: the job gets a
    KeyboardInterrupt (a training saves a checkpoint), answers it and the process ends."""
    from multiprocessing import get_context

    w = scheduler._Worker(get_context("spawn"), None)
    try:
        w.submit(Job("train", smoke_cfg("tworoom"), tmp_path / "m", "sleep"), tmp_path)
        t0 = time.monotonic()
        while not (tmp_path / "sleeping").exists():
            assert w.proc.is_alive() and time.monotonic() - t0 < 60
            time.sleep(0.05)
        t0 = time.monotonic()
        stop_processes([w.proc], grace=30)
        assert time.monotonic() - t0 < 10 and w.proc.exitcode == 0
        what, value = w.result()
        assert what == "error" and isinstance(value, KeyboardInterrupt)
    finally:
        if w.proc.is_alive():
            w.proc.kill()  # by the pid we started
            w.proc.join()


def test_a_fatal_error_in_a_stage_process_stops_the_run_and_the_others_promptly(
        fake, tmp_path, smoke_cfg):
    cfg = smoke_cfg("tworoom")
    data = Job("collect", cfg, tmp_path / "data")
    jobs = [data, Job("train", cfg, tmp_path / "m0", "sleep", 0, (data.folder,)),
            Job("train", cfg, tmp_path / "m1", "full", 0, (data.folder,)),
            Job("train", cfg, tmp_path / "m2", "rwm", 0, (data.folder,))]
    t0 = time.monotonic()
    with pytest.raises(scheduler.Fatal, match="no space left on device while writing"):
        run_jobs(jobs, tmp_path, workers=2)
    assert time.monotonic() - t0 < 30
    pid = int((tmp_path / "sleeping").read_text())
    assert not Path(f"/proc/{pid}").exists() or Path(f"/proc/{pid}/stat").read_text().split(
        ")")[1].split()[0] == "Z"  # stopped (gone, or not reaped yet)
    assert not (tmp_path / "train-rwm.done").exists()


def test_the_reason_of_each_way_to_die():
    assert died(-signal.SIGKILL, int(5.2e9)) == (
        "the stage process was killed by SIGKILL (signal 9) - likely out of memory (peak RSS "
        "5.2 GB of the process and its children); run the same command again to resume it")
    assert died(-signal.SIGKILL, 0).startswith("the stage process was killed by SIGKILL (signal "
                                               "9) - likely out of memory; run")
    assert died(-signal.SIGABRT, 10**9) == ("the stage process was killed by SIGABRT (signal 6); "
                                            "run the same command again to resume it")
    assert died(3).startswith("the stage process exited with code 3 before finishing its job")


@pytest.mark.skipif(not Path("/proc/self/statm").exists(), reason="no /proc")
def test_tree_rss_counts_the_children():
    code = "import sys, time; x = b'1' * (100 * 2**20); print('ok', flush=True); time.sleep(30)"
    child = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline().strip() == "ok"
        assert tree_rss(child.pid) >= 100 * 2**20
        assert tree_rss(os.getpid()) >= tree_rss(child.pid) + 10 * 2**20
    finally:
        child.kill()  # by the pid we started
        child.wait()
    assert tree_rss(child.pid) == 0


# --- a real training killed by its pid (marked faults) --------------------------------------------
def _children(pid: int) -> list[int]:
    out = []
    for t in os.listdir(f"/proc/{pid}/task"):
        with open(f"/proc/{pid}/task/{t}/children") as f:
            out += [int(c) for c in f.read().split()]
    return out


def _stage_processes(pid: int) -> list[int]:
    """The stage processes of the command ``pid`` (its spawned children; not the tracker)."""
    out = []
    for c in _children(pid):
        try:
            cmd = Path(f"/proc/{c}/cmdline").read_bytes()
        except OSError:
            continue
        if b"spawn_main" in cmd:
            out.append(c)
    return out


@pytest.mark.faults
def test_a_training_killed_by_sigkill_fails_its_cell_only_and_the_rerun_resumes(tmp_path):
    runs = tmp_path / "runs"
    args = [sys.executable, "-m", "harness.cli", "run", "table1", "--preset", "smoke", "--env",
            "tworoom", "--method", "rwm", "--set", "train.max_steps=40", "--set",
            "train.val_every=10", "--workers", "1", "--runs", str(runs)]
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    kw = dict(stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env,
              cwd=Path(__file__).parent.parent)
    p = subprocess.Popen(args, start_new_session=True, **kw)
    try:
        t0 = time.monotonic()
        while not any(runs.glob("models/*/checkpoints/last.ckpt")):
            assert p.poll() is None, p.communicate()[0]
            assert time.monotonic() - t0 < 300, "timed out"
            time.sleep(0.05)
        (worker,) = _stage_processes(p.pid)  # one worker: the one training
        os.kill(worker, signal.SIGKILL)
        out, _ = p.communicate(timeout=300)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)  # the group of the command we started
            p.communicate()
    print("\n".join(ln for ln in out.splitlines() if "failed" in ln))
    assert p.returncode == 1, out
    assert "Traceback" not in out
    line = " ".join(out.split())
    assert re.search(r"^failed train tworoom rwm s0: the stage process was killed by SIGKILL .*"
                     r"peak RSS .*; run the same command again to resume it$", out, re.M), out
    assert re.search(r"failed cell train tworoom rwm s0: the stage process was killed by SIGKILL "
                     r"\(signal 9\) - likely out of memory \(peak RSS \d+(\.\d)? [MG]B of the "
                     r"process and its children\); run the same command again to resume it",
                     line), out
    assert "failed cell eval tworoom rwm s0: dependency failed" in line, out
    meta = json.loads(next(runs.glob("results/*/meta.json")).read_text())
    assert set(meta["failures"]) == {"train tworoom rwm s0", "eval tworoom rwm s0"}, meta
    assert list(runs.glob("evals/*")), "the reference rows were not evaluated"
    again = subprocess.run(args, timeout=600, **kw)
    assert again.returncode == 0, again.stdout
    model = next(m for m in (runs / "models").iterdir() if m.is_dir() and "-rwm-" in m.name)
    assert json.loads((model / "summary.json").read_text())["segments"] == 2  # resumed
