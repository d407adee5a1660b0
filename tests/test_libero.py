"""Table 2 (LIBERO-Goal): the RWM/BC models and their training on a tiny dataset in the Arrow
format, the config and keys of ``harness.table2``, the table builder and the CLI's errors; with
the simulator (``harness libero setup``), the smoke preset end to end (``slow``)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from envs.libero_venv import available, unavailable_reason

needs_libero = pytest.mark.skipif(not available(), reason=f"LIBERO unavailable: "
                                  f"{unavailable_reason()}")
B, K, L, D, A, P, R = 4, 2, 2, 8, 7, 8, 16


# --- models ------------------------------------------------------------------------------------
def _model_cfg(**kw):
    from models.libero import LiberoModelConfig

    return LiberoModelConfig(latent_dim=D, cnn_width=4, proprio_hidden=8, task_dim=4,
                             history=K, segment=L, idm_hidden=16, **kw)


def _kwargs(cfg):
    from models.config import TrainConfig

    return dict(model=cfg.model_dump(), train=TrainConfig(max_steps=2).model_dump(),
                resolution=R, action_dim=A, proprio_dim=P, total_steps=2)


@pytest.mark.parametrize("method", ["rwm_libero", "bc_libero"])
def test_losses_and_acting(method):
    import torch

    from models.libero import MODULES, LiberoPolicy

    torch.manual_seed(0)
    cfg = _model_cfg()
    m = MODULES[method](**_kwargs(cfg))
    F = K - 1 + L + 1
    batch = {"frames": torch.randint(0, 255, (B, F, R, R, 3), dtype=torch.uint8),
             "proprio": torch.randn(B, F, P), "actions": torch.randn(B, L, 5 * A),
             "task": torch.randint(0, 10, (B,))}
    out = m.losses(batch)
    assert torch.isfinite(out["loss"]) and out["loss"].requires_grad
    if method == "rwm_libero":
        assert set(out) == {"loss", "l_int", "l_enc", "l_consist", "l_delta"}
        assert float(out["l_delta"]) > 0
    out["loss"].backward()
    assert m.encoder.visual.head.weight.grad is not None
    m.eval()
    pol = LiberoPolicy(m, h=5)
    pol.reset()
    for _ in range(3):
        acts = pol(np.zeros((R, R, 3), np.uint8), np.zeros(P, np.float32), task=2)
        assert acts.shape == (5, A) and np.isfinite(acts).all()
    assert len(pol.hist) == K


def test_delta_rollout_builds_the_path_from_displacements():
    import torch

    from models.libero import RWMLiberoModule

    m = RWMLiberoModule(**_kwargs(_model_cfg()))
    z0, temb = torch.randn(B, D), torch.randn(B, 4)
    path = m.rollout(z0, temb, 3)  # (B, 3, D)
    step1 = z0 + m.delta(z0, temb)
    assert path.shape == (B, 3, D) and torch.allclose(path[:, 0], step1)
    assert torch.allclose(path[:, 1], step1 + m.delta(step1, temb))


def _tiny_dataset(root, episodes=4, steps=30):
    """A LIBERO-Goal-shaped dataset in the Arrow format (two tasks, images every 5 steps)."""
    import hashlib

    from envs.dataset import MANIFEST, SCHEMA_VERSION, TrajectoryDataset, episode_table, write_shard

    rng = np.random.default_rng(0)
    root.mkdir(parents=True)
    n = steps + 1
    rows = {"pixels": rng.integers(0, 255, (episodes * n, R, R, 3), dtype=np.uint8),
            "action": rng.uniform(-1, 1, (episodes * n, A)).astype(np.float32),
            "proprio": rng.normal(size=(episodes * n, P)).astype(np.float32),
            "state": rng.normal(size=(episodes * n, 79)),
            "probe_state": rng.normal(size=(episodes * n, 41)).astype(np.float32),
            "episode": np.repeat(np.arange(episodes) * 1000 + 1, n).astype(np.int32),
            "step": np.tile(np.arange(n), episodes).astype(np.int32)}
    entry = write_shard(episode_table(rows), root / "shard-00000.arrow")
    (root / MANIFEST).write_text(json.dumps({
        "schema_version": SCHEMA_VERSION, "env": "libero_goal", "env_id": "rwm/LiberoGoal-v0",
        "resolution": R, "render_every": 5, "rows": entry["rows"], "episodes": episodes,
        "content_hash": hashlib.sha256(entry["sha256"].encode()).hexdigest()[:16],
        "shards": [entry], "episode_task": [[e * 1000 + 1, e % 2 * 8] for e in
                                            range(episodes)]}))
    return TrajectoryDataset(root)


@pytest.mark.parametrize("method", ["rwm_libero", "bc_libero"])
def test_train_and_load_on_a_tiny_dataset(tmp_path, method, capsys):
    from envs.libero_demos import episode_tasks
    from models.config import TrainConfig
    from models.libero import load, train

    ds = _tiny_dataset(tmp_path / "ds")
    assert set(episode_tasks(ds)) == {0, 8}
    tcfg = TrainConfig(max_steps=3, batch_size=4, val_every=3, precision="32-true")
    out = train(method, ds, tmp_path / "run", model=_model_cfg(), train=tcfg, seed=0)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["steps"] == 3 and json.loads((out / "status.json").read_text())["state"] \
        == "done"
    assert f"train {method}: 3/3 steps" in capsys.readouterr().err  # progress off a terminal
    m = load(out)
    assert m.method == method and not m.training
    assert float(m.action_std.mean()) != 1.0  # the data's statistics travel with the weights
    assert train(method, ds, out, model=_model_cfg(), train=tcfg, seed=0) == out  # not redone


# --- harness.table2: config, keys -------------------------------------------------------------
def test_presets_and_overrides():
    from envs.config import ConfigError
    from harness.table2 import PRESETS, make_config

    for p in PRESETS:
        cfg = make_config(p)
        assert cfg.model.frame_skip % cfg.data.render_every == 0
    paper = make_config("paper")
    assert paper.model.encoder == "vit_small" and paper.eval.episodes == 50
    assert paper.eval.max_steps == 600 and paper.data.resolution % 14 == 0
    cfg = make_config("quick", ["eval.episodes=3", "data.tasks=1,8", "model.lambda_delta=0.5"])
    assert cfg.eval.episodes == 3 and cfg.data.tasks == (1, 8) and cfg.model.lambda_delta == 0.5
    for bad, msg in (("eval.nope=1", "unknown key 'eval.nope'"), ("foo.x=1", "unknown config"),
                     ("eval.episodes=0", "eval.episodes"), ("data.tasks=11", "0..9"),
                     ("noequals", "expected section.field=value")):
        with pytest.raises(ConfigError, match=msg):
            make_config("quick", [bad])
    with pytest.raises(ConfigError, match="unknown preset"):
        make_config("huge")


def test_keys_change_only_what_they_should(tmp_path):
    from harness.table2 import dataset_dir, eval_dir, make_config, model_dir

    base = make_config("quick")
    ev = make_config("quick", ["eval.episodes=2", "eval.workers=1"])
    tr = make_config("quick", ["train.lr=1e-3"])
    assert dataset_dir(base, tmp_path) == dataset_dir(tr, tmp_path)
    assert model_dir(base, "rwm_libero", 0, tmp_path) == model_dir(ev, "rwm_libero", 0, tmp_path)
    assert model_dir(base, "rwm_libero", 0, tmp_path) != model_dir(tr, "rwm_libero", 0, tmp_path)
    assert eval_dir(base, "rwm_libero", 0, tmp_path) != eval_dir(ev, "rwm_libero", 0, tmp_path)
    assert eval_dir(base, "rwm_libero", 0, tmp_path) == eval_dir(
        make_config("quick", ["eval.workers=1"]), "rwm_libero", 0, tmp_path)
    assert model_dir(base, "bc_libero", 0, tmp_path) != model_dir(base, "rwm_libero", 0,
                                                                  tmp_path)


def test_eval_init_states_avoid_the_demonstrations():
    from harness.table2 import init_states, make_config

    cfg = make_config("quick")
    a = init_states(cfg, 3, 0)
    assert len(a) == cfg.eval.episodes and a.min() >= cfg.data.init_split and a.max() < 50
    assert np.array_equal(a, init_states(cfg, 3, 0)) and not np.array_equal(
        a, init_states(cfg, 4, 0))


# --- the table ---------------------------------------------------------------------------------
def test_table2_keeps_published_rows_apart_and_says_it_is_not_comparable():
    import pandas as pd

    from reports import tables
    from reports.render import render

    rows = [{"env": "libero_goal", "method": m, "train_seed": 0, "task": t, "eval_seed": 0,
             "episode": e, "success": (m == "rwm_libero" and e < 3) or (t == 1 and e == 0)}
            for m in ("rwm_libero", "bc_libero") for t in (1, 8) for e in range(4)]
    df = pd.DataFrame(rows)
    meta = {"table": "table2", "comparability": "scripted demonstrations, reduced evaluation: not comparable to "
                             "the published numbers",
            "demo_success": [{"task": 1, "succeeded": 5, "attempts": 6},
                             {"task": 0, "succeeded": 0, "attempts": 3}],
            "protocol": {"eval.episodes": 4, "eval.max_steps": 300}}
    (t,) = tables.experiment_tables(df, meta)
    assert "not comparable to the published numbers" in t.title
    kinds = [b.kind for b in t.blocks]
    assert kinds == ["measured", "reference", "published"]
    rwm, bc = t.blocks[0].rows
    assert rwm[0] == "RWM" and rwm[2 + 1] == "0.75" and rwm[2 + 8] == "0.75"
    assert rwm[2 + 0] == "-" and bc[2 + 1] == "0.25" and bc[2 + 8] == "0.00"
    assert rwm[-2] == "0.75" and bc[-2] == "0.12"
    assert t.blocks[1].rows[0][2:4] == ["0/3", "5/6"]
    pub = {r[0]: r for r in t.blocks[2].rows}
    assert pub["RWM"][-2] == "0.930" and pub["OpenVLA-OFT (external)"][-2] == "0.970"
    for fmt in ("md", "tex", "html", "text"):
        assert "0.930" in render(t, fmt)


def test_cli_run_table2_without_libero_is_one_line(monkeypatch, tmp_path):
    from typer.testing import CliRunner

    from envs import libero_venv as libero
    from harness.cli import app

    monkeypatch.setenv("RWM_LIBERO_PYTHON", str(tmp_path / "missing-python"))
    libero._check.cache_clear()
    try:
        res = CliRunner().invoke(app, ["run", "table2", "--preset", "smoke", "--runs",
                                       str(tmp_path / "runs")])
        assert res.exit_code == 2, res.output
        assert "LIBERO is not available" in res.output and "harness libero setup" in res.output
        res = CliRunner().invoke(app, ["run", "table2", "--set", "eval.nope=1", "--runs",
                                       str(tmp_path / "runs")])
        assert res.exit_code == 2 and "unknown key 'eval.nope'" in res.output
        res = CliRunner().invoke(app, ["libero", "--help"])
        assert res.exit_code == 0 and "setup" in res.output
    finally:
        libero._check.cache_clear()


# --- with the simulator ----------------------------------------------------------------------
@pytest.mark.slow
@needs_libero
def test_table2_smoke_end_to_end(tmp_path):
    import pandas as pd

    from harness.table2 import NOT_COMPARABLE, run

    out = run("smoke", tmp_path / "runs", log=lambda *_: None)
    meta = json.loads((out / "meta.json").read_text())
    df = pd.read_parquet(out / "episodes.parquet")
    assert meta["experiment"] == "table2" and meta["comparability"] == NOT_COMPARABLE
    assert set(df["method"]) == {"rwm_libero", "bc_libero"} and set(df["task"]) == {8}
    assert meta["demo_success"][0]["succeeded"] >= 1 and not meta["failures"]
