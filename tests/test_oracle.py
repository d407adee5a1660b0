"""The state-oracle ceiling: the latent is the standardised probe state (angles as cos/sin)."""

import numpy as np
import torch

from models.oracle import StateFeatures


def test_state_features_standardise_and_do_not_jump_at_the_wrap():
    rng = np.random.default_rng(0)
    s = np.stack([rng.uniform(0, 500, 1000), rng.uniform(0, 2 * np.pi, 1000)], 1)  # x, angle
    f = StateFeatures(2, angles=(1,))
    f.fit(s)
    z = f(torch.as_tensor(s)).numpy()
    assert z.shape == (1000, 3)  # x, cos, sin
    np.testing.assert_allclose(z.mean(0), 0, atol=1e-4)
    np.testing.assert_allclose(z.std(0), 1, atol=1e-2)
    a = f(torch.tensor([[100.0, 2 * np.pi - 1e-3]])).numpy()
    b = f(torch.tensor([[100.0, 1e-3]])).numpy()
    assert np.abs(a - b).max() < 0.01  # 2 mrad apart across the wrap: nearly the same latent


def test_oracle_trains_and_plans_through_the_pipeline(smoke_model, smoke_cfg, smoke_runs):
    import pandas as pd

    from envs.files import read_json
    from harness.stages import evaluate, open_dataset
    from models.checkpoints import load_module
    from models.methods import load, method

    cfg = smoke_cfg("tworoom")
    run = smoke_model("tworoom", "oracle")
    summary = read_json(run / "summary.json")
    assert summary["steps"] == cfg.train.max_steps
    module = load_module(run)
    ds = open_dataset(cfg, smoke_runs)
    # the latent is the standardised probe state (TwoRoom: agent x, y), fitted on the data
    z = module.encode_states(torch.as_tensor(ds.probe_state, dtype=torch.float64)).numpy()
    assert z.shape == (len(ds), 2)
    assert np.abs(z.mean(0)).max() < 0.2 and np.all(np.abs(z.std(0) - 1) < 0.2)
    planner = load(method("oracle").planner)(module, cfg.plan)
    assert planner.source == "probe"
    out = evaluate(cfg, "oracle", 0, smoke_runs)
    df = pd.read_parquet(out / "episodes.parquet")
    assert len(df) == cfg.eval.episodes * len(cfg.eval.eval_seeds) and set(df.method) == {"oracle"}
