"""The paper-preset rehearsal (``harness run EXPERIMENT --rehearse``): the prediction arithmetic
on made-up measurements (default session) and whole rehearsals (marked ``slow``)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from harness.config import apply_overrides, make_config
from harness.rehearse import (
    STATE_CUTS,
    Cuts,
    cut_overrides,
    default_cuts,
    predict_job,
    rehearse,
    schedule,
)
from harness.scheduler import Job

ROOT = Path(__file__).resolve().parents[1]


def _job(kind, overrides=(), method="rwm", env="pusht"):
    cfg = apply_overrides(make_config("paper", env), list(overrides))
    return Job(kind, cfg, Path(f"/x/{kind}-{env}-{method}"), method if kind != "collect" else "")


COLLECT = {"wall_s": 12.0, "cpu_s": 6.0, "collect_s": 10.0, "env_steps": 400, "disk": 4e7,
           "base_rss": 3e8, "peak_rss": 5e8}
"""A collection that waited half its wall time for a core (busy share 0.5)."""


def _train(batch, step_cpu, peak):
    return {"wall_s": 60.0, "cpu_s": 40.0, "children_cpu_s": 4.0, "batch": batch, "frames": 8,
            "step_cpu": [step_cpu, step_cpu], "val_cpu": 2.0, "val_samples": 10,
            "train_samples": 315, "val_samples_split": 35, "data_episodes": 2, "disk": 1e8,
            "ckpt": 6e7, "base_rss": 3e8, "peak_rss": peak}


def test_collection_scales_with_the_episodes():
    one = predict_job(_job("collect"), {4: COLLECT}, cpu_cores=2)
    two = predict_job(_job("collect", ["data.episodes=4000"]), {4: COLLECT}, cpu_cores=2)
    # idle-core cost: 10 s of collection at a busy share of 0.5 is 5 s for 400 env steps
    assert one["units"] == 2000 * 200
    assert one["cpu_s"] == pytest.approx(1.0 + 400_000 * 5.0 / 400 / 2)  # 2 of 8 workers busy
    assert one["gpu_s"] == pytest.approx(1.0 + 400_000 * 5.0 / 400 / 8)  # 8 workers, 16 cores
    assert two["cpu_s"] - two["fixed_s"] == pytest.approx(2 * (one["cpu_s"] - one["fixed_s"]))
    assert two["disk"] == pytest.approx(2 * one["disk"]) == pytest.approx(800_000 * 1e5)
    assert one["peak"] == pytest.approx(3e8 + 8 * 2e8)  # data.workers=8 processes at once


def test_training_fits_step_cost_and_memory_over_the_batch():
    meas = {4: _train(4, 0.5, 1.0e9), 8: _train(8, 0.9, 1.2e9)}
    p = predict_job(_job("train"), meas, cpu_cores=2)
    # 175 segments per episode x 2000 episodes, the preset's 10 % for validation
    n = 175 * 2000
    n_val = round(n * 0.1)
    steps = 10 * ((n - n_val) // 128)
    assert p["units"] == steps
    step = 0.1 + 0.1 * 128  # fitted: 0.1 s + 0.1 s per sample
    # 20 batches at each validation, then the final one: 100 batches of the split
    val_n = (steps // 250) * 20 * 128 + min(100 * 128, n_val)
    val_rate = 4.0 / 20
    assert p["cpu_s"] == pytest.approx(p["fixed_s"] + steps * step + val_n * val_rate)
    # CPU outside the steps and validation, plus the children's CPU over the cores (median)
    assert p["fixed_s"] == pytest.approx(((40 - 1.0 - 2 + 2) + (40 - 1.8 - 2 + 2)) / 2)
    assert p["peak"] == pytest.approx(0.8e9 + 0.05e9 * 128)
    # the GPU (assumed 6000 images/s, 8 frames per segment)
    assert p["gpu_s"] == pytest.approx(p["fixed_s"] + steps * 128 * 8 / 6000
                                       + val_n * 8 / 6000 / 3)
    assert p["source"] == "assumption"
    bench = {"samples_s": 1000.0, "episodes_s": 2.0, "peak_gib": 9.5, "method": "rwm",
             "device": "H100"}
    q = predict_job(_job("train"), meas, cpu_cores=2, bench=bench)
    assert q["gpu_s"] == pytest.approx(q["fixed_s"] + steps * 128 / 1000
                                       + val_n / 1000 / 3)
    assert q["gpu_mem"] == pytest.approx(9.5 * 2**30) and q["source"].startswith("bench")
    twice = predict_job(_job("train", ["train.epochs=20"]), meas, cpu_cores=2)
    assert twice["units"] == 2 * steps
    # frames embedded once before the first step (GC-IDM): 400 of the 2 episodes in 3 s of
    # the setup's CPU, so 400,000 for 2000 episodes in 3000 s, outside the fixed cost
    emb = {b: {**x, "embed_rows": 400, "embed_cpu": 3.0} for b, x in meas.items()}
    e = predict_job(_job("train"), emb, cpu_cores=2)
    assert e["fixed_s"] == pytest.approx(p["fixed_s"] - 3.0)
    assert e["embed_s"] == pytest.approx(3000.0) and p["embed_s"] == 0
    assert e["cpu_s"] == pytest.approx(p["cpu_s"] - 3.0 + 3000.0)
    assert e["gpu_s"] == pytest.approx(p["gpu_s"] - 3.0 + 400_000 / 6000 / 3)


def test_evaluation_scales_with_episodes_and_seeds():
    m = {"wall_s": 30.0, "cpu_s": 15.0, "episode_sum_s": 20.0, "episode_s": 10.0,
         "plan_s": 6.0, "episodes": 2, "disk": 2e4, "peak_rss": 9e8}
    p = predict_job(_job("eval"), {4: m}, cpu_cores=2)
    assert p["units"] == 300
    assert p["cpu_s"] == pytest.approx(5.0 + 300 * 5.0)  # busy share 0.5
    assert p["gpu_s"] == pytest.approx(5.0 + 300 * (2.0 + 3.0 / 30))
    q = predict_job(_job("eval", ["eval.eval_seeds=0"]), {4: m}, cpu_cores=2)
    assert q["cpu_s"] - 5.0 == pytest.approx((p["cpu_s"] - 5.0) / 3)


def test_schedule_runs_dependencies_in_order_on_the_workers():
    a, b, c, d = (Path(x) for x in "abcd")
    jobs = [(a, (), 10.0), (b, (a,), 5.0), (c, (a,), 5.0), (d, (), 12.0)]
    assert schedule(jobs, 1) == pytest.approx(32.0)
    assert schedule(jobs, 2) == pytest.approx(17.0)  # a then b, d then c
    assert schedule(jobs, 8) == pytest.approx(15.0)


def test_cuts_keep_sizes_and_cut_counts():
    cfg = make_config("paper", "pusht")
    cut = apply_overrides(cfg, cut_overrides(cfg, Cuts(), 4))
    assert (cut.data.resolution, cut.model.encoder, cut.model.latent_dim) == (224, "vit_tiny",
                                                                              192)
    assert (cut.train.num_workers, cut.plan.cem_samples, cut.plan.cem_iters) == (6, 300, 30)
    assert (cut.eval.num_envs, cut.data.episode_steps) == (cfg.eval.num_envs, 200)
    assert (cut.data.episodes, cut.train.epochs, cut.train.max_steps) == (2, 0, 3)
    assert (cut.train.batch_size, cut.eval.episodes, cut.eval.eval_seeds) == (4, 2, (0,))
    with pytest.raises(Exception, match="at least 2 training steps"):
        Cuts(steps=1).check()


def test_state_track_rehearses_enough_units_to_measure_them():
    """On the state track the default cuts would time start-up (2 episodes of render-free
    physics, 3 MLP steps at batch 4 and 8): it rehearses 50 episodes, 30 steps at the preset's
    batch and half of it, 10 evaluation episodes; every other preset keeps the default cuts."""
    state = make_config("state", "tworoom")
    assert default_cuts(state) == STATE_CUTS and STATE_CUTS.batches[-1] == state.train.batch_size
    STATE_CUTS.check()
    cut = apply_overrides(state, cut_overrides(state, default_cuts(state), 128))
    assert (cut.model.encoder, cut.data.render, cut.data.episodes) == ("mlp", False, 50)
    assert (cut.train.max_steps, cut.train.batch_size, cut.eval.episodes) == (30, 128, 10)
    assert default_cuts(make_config("paper", "pusht")) == Cuts()  # the ViT at 224 px
    # the CNN at its preset's batch and a quarter of it (quick: a fit from 4 and 8 was noisy)
    assert default_cuts(make_config("quick", "pusht")) == Cuts(batches=(16, 64))
    assert default_cuts(make_config("smoke", "pusht")) == Cuts(batches=(4, 16))
    assert default_cuts(apply_overrides(make_config("quick", "pusht"), [
        "model.encoder=mlp", "data.render=false"])) == STATE_CUTS


def _harness(*args, runs):
    return subprocess.run([sys.executable, "-m", "harness.cli", *args, "--runs", str(runs)],
                          cwd=ROOT, capture_output=True, text=True, timeout=3600)


def test_cli_rejects_bad_rehearsals(tmp_path):
    r = _harness("run", "table2", "--rehearse", runs=tmp_path)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "no rehearsal" in r.stderr
    r = _harness("run", "table1", "--rehearse", "--launcher", "submitit-local", runs=tmp_path)
    assert r.returncode == 2 and "--rehearse runs here" in r.stderr
    r = _harness("run", "table1", "--rehearse", "--preset", "nope", runs=tmp_path)
    assert r.returncode == 2 and "unknown preset" in r.stderr


def _check(report: dict, kinds=("collect", "train", "eval")):
    stages = report["stages"]
    assert {s["kind"] for s in stages} == set(kinds)
    for s in stages:
        assert s["cpu_s"] > 0 and s["gpu_s"] > 0 and s["disk"] > 0 and s["peak"] > 0, s
    t = report["totals"]
    assert 0 < t["cpu_wall_s"] <= t["cpu_s_sum"] and 0 < t["gpu_wall_s"]


@pytest.mark.slow
def test_rehearsal_smoke_table1_end_to_end(tmp_path):
    """The whole rehearsal through the command (smoke sizes, TwoRoom, every table1 method),
    then predictions again from its measurements for twice the episodes."""
    r = _harness("run", "table1", "--preset", "smoke", "--env", "tworoom", "--rehearse",
                 runs=tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "Rehearsal of table1 (smoke)" in r.stdout and "total (scheduled)" in r.stdout
    folder = tmp_path / "rehearsal" / "table1-smoke"
    report = json.loads((folder / "rehearsal.json").read_text())
    _check(report)
    methods = {s["method"] for s in report["stages"] if s["kind"] == "eval"}
    assert methods == {"rwm", "lewm", "gcidm", "oracle", "oracle_gc", "random", "noop"}
    again = rehearse("table1", preset="smoke", runs=tmp_path, envs=["tworoom"],
                     overrides=["data.episodes=8"], reuse=True, show=False)
    c1 = next(j for j in report["jobs"] if j["kind"] == "collect")
    c2 = next(j for j in again["jobs"] if j["kind"] == "collect")
    assert c2["units"] == 2 * c1["units"]
    assert c2["cpu_s"] - c2["fixed_s"] == pytest.approx(2 * (c1["cpu_s"] - c1["fixed_s"]))


@pytest.mark.slow
def test_rehearsal_paper_preset(tmp_path):
    """The paper preset at its real sizes (224 px, ViT-Tiny, 6 loader workers, CEM 300 x 30),
    counts cut: TwoRoom with RWM and the floors."""
    r = _harness("run", "table1", "--preset", "paper", "--env", "tworoom", "--method", "rwm",
                 "--rehearse", runs=tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    report = json.loads((tmp_path / "rehearsal" / "table1-paper" / "rehearsal.json")
                        .read_text())
    _check(report)
    train = next(j for j in report["jobs"] if j["kind"] == "train")
    assert train["units"] > 1000  # 10 epochs of 2000 episodes at batch 128
