"""The state track: every method reads the probe state through an MLP encoder, on render-free
data; the oracle_gc ceiling; no frame read or drawn where none is needed; validation on a fixed
subset during training."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
import torch
from typer.testing import CliRunner

from harness.cli import app

STATE = ("--preset", "state_smoke")
B, F, P = 4, 5, 2  # batch, frames per sample, TwoRoom's probe state


def harness(*args: str):
    return CliRunner().invoke(app, list(args))


@pytest.fixture(scope="module")
def state_runs(tmp_path_factory):
    return tmp_path_factory.mktemp("state_runs")


def test_table1_on_the_state_track(state_runs):
    """`harness run table1 --preset state_smoke`: every learned method, both ceilings and the
    floors, on a dataset without frames."""
    res = harness("run", "table1", *STATE, "--env", "tworoom", "--workers", "1",
                  "--runs", str(state_runs))
    assert res.exit_code == 0, res.output
    folder = next((state_runs / "results").glob("table1-state_smoke*"))
    rows = pd.read_parquet(folder / "episodes.parquet")
    assert set(rows.method) == {"rwm", "lewm", "gcidm", "oracle", "oracle_gc", "random", "noop"}
    meta = json.loads((folder / "meta.json").read_text())
    (data,) = meta["datasets"].values()
    assert data["episodes"] == 6
    manifest = json.loads((state_runs / next(iter(meta["datasets"])) / "manifest.json")
                          .read_text())
    assert manifest["frames"] is False
    for cell in meta["cells"].values():
        assert cell["config"]["model"]["encoder"] == "mlp"
    # typical failures are drawn from the recorded states, though nothing read frames: every
    # cell with a failed episode in its first eval seed has a strip of start, end and goal
    first = rows[rows.eval_seed == rows.eval_seed.min()]
    failing = set(first[~first.success].cell)
    assert failing  # the floors fail on 4 episodes
    for cid, cell in meta["cells"].items():
        if cid in failing:
            png = folder / cell["failure_strip"]
            assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        else:
            assert "failure_strip" not in cell


def test_the_results_describe_the_data_at_the_evaluated_goal_offset(state_runs):
    """The dataset's provenance in a results folder (object motion, already-solved starts) is
    the one for the run's ``eval.goal_offset``, not the collection's default."""
    res = harness("run", "table1", *STATE, "--env", "tworoom", "--method", "random",
                  "--workers", "1", "--runs", str(state_runs), "--set", "eval.goal_offset=20")
    assert res.exit_code == 0, res.output
    metas = [json.loads(p.read_text()) for p in (state_runs / "results").glob("*/meta.json")]
    (meta,) = [m for m in metas if m["protocol"]["eval.goal_offset"] == 20]
    (data,) = meta["datasets"].values()
    assert data["provenance"]["goal_offset"] == 20
    assert data["provenance"]["already_solved_pairs"] == 6 * (61 - 20)


def test_typical_failures_are_spread_over_the_final_distances():
    from harness.evaluate import EpisodeResult, typical_failures

    dist = [5.0, 0.1, 9.0, 3.0, 7.0, 1.0, 2.0]
    res = [EpisodeResult(i == 1, 3 if i == 1 else -1, d, False, 0.0) for i, d in enumerate(dist)]
    # failures by distance: 1.0 (5), 2.0 (6), 3.0 (3), 5.0 (0), 7.0 (4), 9.0 (2)
    assert typical_failures(res, 3) == [6, 0, 2]  # quantiles 1/6, 3/6, 5/6
    assert typical_failures(res, 1) == [0]  # the median failure
    assert sorted(typical_failures(res, 10)) == [0, 2, 3, 4, 5, 6]  # no more than there are
    assert typical_failures(res[1:2], 3) == [] and typical_failures(res, 0) == []


@pytest.mark.parametrize("method", ["rwm", "lewm", "gcidm"])
def test_learned_methods_read_probe_states(state_runs, method):
    from harness.config import make_config
    from harness.runs import model_dir
    from models.checkpoints import load_module

    cfg = make_config("state_smoke", "tworoom")
    run = model_dir(cfg, method, 0, state_runs)
    mod = load_module(run)
    assert mod.reads_state
    z = mod.encode(torch.randn(B, F, P))  # (B, F, D) from probe states
    assert z.shape[:2] == (B, F)
    # the state encoder's input standardisation was fitted on the training rows
    feats = mod.encoder.backbone.features if method == "rwm" else None
    if feats is not None:
        assert not torch.allclose(feats.std, torch.ones_like(feats.std))
    # the summary says what validation cost: during training (its fixed subset, validated at
    # steps 6 and 12 of 12) and once at the end on the whole split, with their share
    s = json.loads((run / "summary.json").read_text())
    assert s["val_s"] > 0 and s["final_val_s"] > 0
    assert 0 < s["val_share"] < 1
    # val_share is computed before wall_s is rounded to 0.1 s: compare within that rounding
    val = s["val_s"] + s["final_val_s"]
    lo, hi = (val / (s["wall_s"] + d + s["final_val_s"]) for d in (0.05, -0.05))
    assert lo - 0.002 <= s["val_share"] <= hi + 0.002, (s["val_share"], lo, hi)


def test_state_evaluation_draws_only_the_strip(monkeypatch):
    """A planner that reads probe states gets no frames: the env draws only the episodes kept
    for the strip (their replans and goal)."""
    from envs.tworoom import TwoRoom
    from harness.evaluate import run_episodes
    from models.planners import NoopPlanner

    calls = {"n": 0}
    original = TwoRoom.render

    def counting(self):
        calls["n"] += 1
        return original(self)

    env = TwoRoom(resolution=32)
    env.reset(seed=0)
    monkeypatch.setattr(TwoRoom, "render", counting)
    starts = np.stack([env.get_state()] * 4)
    goals = starts + 3.0
    res = run_episodes("tworoom", NoopPlanner(), starts, goals, resolution=32, budget=10,
                       goal_offset=5, num_envs=2, keep_frames=0)
    assert len(res) == 4 and calls["n"] == 0
    res = run_episodes("tworoom", NoopPlanner(), starts, goals, resolution=32, budget=10,
                       goal_offset=5, num_envs=2, keep_frames=1)
    assert 0 < calls["n"] <= 4  # the one kept episode: its goal and frames at replans
    assert res[0].frames is not None and res[1].frames is None


def test_pixel_encoder_on_render_free_data_is_one_line(tmp_path):
    res = harness("train", "--env", "tworoom", *STATE, "--set", "model.encoder=cnn",
                  "--runs", str(tmp_path))
    assert res.exit_code == 2, res.output
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and "data.render=false" in lines[0] and "model.encoder=mlp" in lines[0]


def test_validation_reads_a_fixed_subset_then_the_whole_split(smoke_dataset):
    from models.data import SegmentDataModule

    ds = smoke_dataset("tworoom")
    dm = SegmentDataModule(ds, frame_skip=5, segment=3, history=3, batch_size=4, seed=0,
                           val_frac=0.5, val_batches=2, frames=False)
    assert len(dm.val_subset) == 8 < len(dm.val_set)
    assert set(dm.val_subset.anchors) <= set(dm.val_set.anchors)
    again = SegmentDataModule(ds, frame_skip=5, segment=3, history=3, batch_size=4, seed=0,
                              val_frac=0.5, val_batches=2, frames=False)
    assert np.array_equal(again.val_subset.anchors, dm.val_subset.anchors)  # seeded
    batches = list(dm.val_dataloader())
    assert sum(len(b["actions"]) for b in batches) == 8
    assert "frames" not in batches[0]  # a model that reads probe states loads no frame
    dm.full_validation()
    assert sum(len(b["actions"]) for b in dm.val_dataloader()) == len(dm.val_set)
    # a bounded final validation: its own seeded subset, larger than the one during training
    capped = SegmentDataModule(ds, frame_skip=5, segment=3, history=3, batch_size=4, seed=0,
                               val_frac=0.5, val_batches=1, final_val_batches=3, frames=False)
    assert len(capped.final_val_set) == 12 < len(capped.val_set)
    assert set(capped.final_val_set.anchors) <= set(capped.val_set.anchors)
    capped.full_validation()
    assert sum(len(b["actions"]) for b in capped.val_dataloader()) == 12
    # larger than the split: the whole split
    whole = SegmentDataModule(ds, frame_skip=5, segment=3, history=3, batch_size=4, seed=0,
                              val_frac=0.5, final_val_batches=1000, frames=False)
    assert whole.final_val_set is whole.val_set


@pytest.mark.parametrize("val_frac", [0.001, 0.999])
def test_a_validation_split_leaves_segments_on_both_sides(smoke_dataset, val_frac):
    """``train.val_frac`` near 0 or 1 keeps at least one segment in each split, disjoint (at
    0.999 every segment but one went to validation; at 1 - 1/n all of them did before, and the
    training logged NaN)."""
    from models.data import SegmentDataModule

    ds = smoke_dataset("tworoom")
    dm = SegmentDataModule(ds, frame_skip=5, segment=3, history=3, batch_size=4, seed=0,
                           val_frac=val_frac, frames=False)
    n = len(dm.view.anchors)
    assert len(dm.train_anchors) >= 1 and len(dm.val_anchors) >= 1
    assert len(dm.train_anchors) + len(dm.val_anchors) == n
    assert not set(dm.train_anchors) & set(dm.val_anchors)
    assert dm.train_batches >= 1 and np.isfinite(dm.mean).all() and np.isfinite(dm.std).all()


def test_which_methods_read_frames():
    """The state oracle trains without reading a frame (its DataModule loads none)."""
    from models.config import ModelConfig
    from models.methods import reads_frames

    assert not reads_frames("oracle", ModelConfig()) and not reads_frames("oracle_gc",
                                                                          ModelConfig())
    assert reads_frames("rwm", ModelConfig()) and not reads_frames("rwm",
                                                                   ModelConfig(encoder="mlp"))


def test_scaling_data_plans_three_datasets_at_one_step_budget(tmp_path):
    """scaling_data: one dataset per size (the step budget fixed), RWM and the oracle per env;
    refused off the state track (its largest datasets are too large to render)."""
    from harness.config import ConfigError
    from harness.experiments import plan
    from harness.runs import dataset_dir

    p = plan("scaling_data", preset="state_smoke", runs=tmp_path)
    assert {c.tag for c in p.cells} == {"episodes500", "episodes2000", "episodes10000"}
    assert {c.method for c in p.cells} == {"rwm", "oracle"}
    for env in ("pusht", "tworoom"):
        cells = [c for c in p.cells if c.env == env and c.method == "rwm"]
        assert len({dataset_dir(c.cfg, tmp_path) for c in cells}) == 3
        assert {c.cfg.train.max_steps for c in cells} == {12}
        assert {c.cfg.data.episodes for c in cells} == {500, 2000, 10000}
    with pytest.raises(ConfigError, match="state track"):
        plan("scaling_data", preset="quick", runs=tmp_path)


def test_scaling_on_the_state_track_trains_beyond_its_preset_budget(tmp_path):
    """scaling on the state track: a quarter of, the same as and four times the state preset's
    5,000 steps (the pixel axis stops at 3,200); the pixel axis elsewhere; either way a
    ``--set train.max_steps`` is refused with the tags it names."""
    from harness.config import ConfigError
    from harness.experiments import plan

    p = plan("scaling", preset="state", runs=tmp_path, envs=["pusht"])
    assert set(p.tags) == {"steps1250", "steps5000", "steps20000"}
    assert {c.cfg.train.max_steps for c in p.cells} == {1250, 5000, 20000}
    assert {c.cfg.model.encoder for c in p.cells} == {"mlp"}
    def trained(q):  # the model folders of a plan's RWM cells, by training seed
        return {j.seed: j.folder for j in q.jobs if j.kind == "train" and j.method == "rwm"
                and j.cfg.train.max_steps == 5000}
    table1 = plan("table1", preset="state", runs=tmp_path, envs=["pusht"], methods=["rwm"])
    assert trained(p) == trained(table1) != {}  # the 5,000-step point is Table 1's model
    q = plan("scaling", preset="quick", runs=tmp_path, envs=["pusht"])
    assert {c.cfg.train.max_steps for c in q.cells} == {400, 800, 1600, 3200}
    with pytest.raises(ConfigError, match="steps1250, steps5000, steps20000"):
        plan("scaling", preset="state", runs=tmp_path, overrides=["train.max_steps=10"])


def test_scaling_table_and_figure_over_episodes(tmp_path):
    """The scaling table and figure read the data axis (``episodes``) like the steps axis."""
    from reports import figures, tables
    from reports.render import render

    rows = []
    for n, sr in ((500, 0.2), (2000, 0.5), (10000, 0.9)):
        for m in ("rwm", "oracle"):
            for ep in range(10):
                rows.append({"env": "tworoom", "method": m, "train_seed": 0, "eval_seed": 0,
                             "episode": ep, "success": ep < sr * 10, "hard": ep % 2 == 0,
                             "episodes": n, "tag": f"episodes{n}", "goal_offset": 25,
                             "budget": 50, "preset": "state"})
    df = pd.DataFrame(rows)
    meta = {"table": "scaling", "tags": {f"episodes{n}": [f"data.episodes={n}"]
                                         for n in (500, 2000, 10000)}}
    assert tables.scaling_axis(meta) == "episodes"
    assert tables.scaling_axis({"tags": {"steps400": ["train.max_steps=400"]}}) == "max_steps"
    t = tables.experiment_tables(df, meta)[0]
    text = render(t, "md")
    assert "Episodes" in text and "10000" in text and "90.0" in text and "20.0" in text
    assert figures.scaling_figure(df, tmp_path, axis="episodes").exists()
