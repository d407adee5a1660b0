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
    from harness.pipeline import evaluate, make_planner
    from harness.runs import read_json

    run = smoke_model("tworoom", "oracle")
    summary = read_json(run / "summary.json")
    assert summary["steps"] == smoke_cfg("tworoom").train.max_steps
    planner = make_planner(smoke_cfg("tworoom"), "oracle", 0, smoke_runs)
    assert planner.source == "probe"
    out = evaluate(smoke_cfg("tworoom"), "oracle", 0, smoke_runs)
    assert read_json(out / "status.json")["state"] == "done"
