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


@pytest.mark.parametrize("method", ["rwm", "lewm", "gcidm"])
def test_learned_methods_read_probe_states(state_runs, method):
    from harness.config import make_config
    from harness.runs import model_dir
    from models.train import load_module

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


def test_which_methods_read_frames():
    """The state oracle trains without reading a frame (its DataModule loads none)."""
    from models.config import ModelConfig
    from models.methods import reads_frames

    assert not reads_frames("oracle", ModelConfig()) and not reads_frames("oracle_gc",
                                                                          ModelConfig())
    assert reads_frames("rwm", ModelConfig()) and not reads_frames("rwm",
                                                                   ModelConfig(encoder="mlp"))
