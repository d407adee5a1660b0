"""Table 2 (LIBERO-Goal): the RWM/BC models and their training (``models.train``) on a tiny
dataset in the Arrow format, its config, keys and cells as an experiment, the table builder and
the CLI's errors; with the simulator (``harness libero setup``), the smoke preset end to end
(``slow``)."""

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
    path = m.rollout(z0[:, None], temb, 3)  # (B, 3, D)
    step1 = z0 + m.delta(z0, temb)
    assert path.shape == (B, 3, D) and torch.allclose(path[:, 0], step1)
    assert torch.allclose(path[:, 1], step1 + m.delta(step1, temb))


def test_a_delta_predictor_with_history_reads_the_last_latents_and_slides_over_its_own():
    """``model.delta_history=2``: D reads (z_{t-1}, z_t); its second step reads (z_t, z^_{t+1});
    the training loss and the policy feed it the window; more than ``model.history`` is refused;
    the default keeps the models' keys."""
    import torch
    from pydantic import ValidationError

    from harness.config import apply_overrides, make_config
    from harness.runs import model_key
    from models.libero import LiberoPolicy, RWMLiberoModule

    torch.manual_seed(0)
    m = RWMLiberoModule(**_kwargs(_model_cfg(delta_history=2)))
    win, temb = torch.randn(B, 2, D), torch.randn(B, 4)
    path = m.rollout(win, temb, 2)
    step1 = win[:, 1] + m.delta(win.flatten(-2), temb)
    step2 = step1 + m.delta(torch.cat([win[:, 1], step1], -1), temb)
    assert torch.allclose(path[:, 0], step1) and torch.allclose(path[:, 1], step2)
    other = win.clone()
    other[:, 0] += 1.0  # the older latent changes the displacement
    assert not torch.allclose(m.rollout(other, temb, 1), path[:, :1])
    F = K - 1 + L + 1
    batch = {"frames": torch.randint(0, 255, (B, F, R, R, 3), dtype=torch.uint8),
             "proprio": torch.randn(B, F, P), "actions": torch.randn(B, L, 5 * A),
             "task": torch.randint(0, 10, (B,))}
    out = m.losses(batch)
    out["loss"].backward()
    assert torch.isfinite(out["loss"]) and m.delta.net[0].weight.grad is not None
    m.eval()
    pol = LiberoPolicy(m, h=5)
    pol.reset()
    for _ in range(2):
        assert np.isfinite(pol(np.zeros((R, R, 3), np.uint8), np.zeros(P, np.float32),
                               task=1)).all()
    with pytest.raises(ValidationError, match="delta_history"):
        _model_cfg(delta_history=K + 1)
    state = make_config("state", "libero_goal")
    assert "delta_history" not in model_key(state, "rwm_libero", 0)["model"]
    two = apply_overrides(state, ["model.delta_history=2"])
    assert model_key(two, "rwm_libero", 0)["model"]["delta_history"] == 2


def test_the_delta_predictor_can_be_trained_towards_the_constructed_path():
    """``model.delta_target=interpolation``: L_delta is zero exactly when the rollout follows the
    straight path z_t -> z_{t+L} (what L_int trains the IDM on), not the encoded latents; the
    default's target stays the encoded ones; only the non-default value enters the key."""
    import torch

    from harness.config import apply_overrides, make_config
    from harness.runs import model_key
    from models.libero import RWMLiberoModule
    from models.rwm import construct

    torch.manual_seed(0)
    F = K - 1 + L + 1
    z = torch.randn(B, F, D)
    batch = {"frames": torch.zeros(B, F, R, R, 3, dtype=torch.uint8),
             "proprio": torch.zeros(B, F, P), "actions": torch.randn(B, L, 5 * A),
             "task": torch.zeros(B, dtype=torch.long)}
    seg = z[:, K - 1:]
    line = construct(seg[:, 0], seg[:, -1], L)[:, 1:]
    for target, follows in (("interpolation", line), ("next", seg[:, 1:])):
        m = RWMLiberoModule(**_kwargs(_model_cfg(delta_target=target)))
        m.encode = lambda obs, p: z
        m.rollout = lambda window, temb, steps, f=follows: f[:, :steps]
        assert float(m.losses(batch)["l_delta"]) == 0.0
        other = line if target == "next" else seg[:, 1:]
        m.rollout = lambda window, temb, steps, f=other: f[:, :steps]
        assert float(m.losses(batch)["l_delta"]) > 0.01
    state = make_config("state", "libero_goal")
    assert "delta_target" not in model_key(state, "rwm_libero", 0)["model"]
    interp = apply_overrides(state, ["model.delta_target=interpolation"])
    assert model_key(interp, "rwm_libero", 0)["model"]["delta_target"] == "interpolation"


def test_l_int_can_decode_the_delta_predictors_path():
    """``model.int_path=delta``: L_int's IDM decodes the delta predictor's rollout (the path RWM
    acts on): with a rollout that follows the encoded latents it is L_enc exactly; with another
    it differs and its gradient reaches the predictor; the default decodes the straight path."""
    import torch

    from models.libero import RWMLiberoModule

    torch.manual_seed(0)
    F = K - 1 + L + 1
    batch = {"frames": torch.randint(0, 255, (B, F, R, R, 3), dtype=torch.uint8),
             "proprio": torch.randn(B, F, P), "actions": torch.randn(B, L, 5 * A),
             "task": torch.randint(0, 10, (B,))}
    m = RWMLiberoModule(**_kwargs(_model_cfg(int_path="delta")))
    real = m.rollout
    z = m.encode(m.observations(batch), batch["proprio"]).detach()
    m.encode = lambda obs, p: z
    m.rollout = lambda window, temb, steps: z[:, K:K + steps]
    out = m.losses(batch)
    assert torch.allclose(out["l_int"], out["l_enc"])
    m.rollout = real
    out = m.losses(batch)
    assert not torch.allclose(out["l_int"], out["l_enc"])
    out["l_int"].backward()
    assert m.delta.net[0].weight.grad.abs().sum() > 0
    line = RWMLiberoModule(**_kwargs(_model_cfg()))
    line.load_state_dict(m.state_dict())
    line.encode = lambda obs, p: z
    assert not torch.allclose(line.losses(batch)["l_int"], out["l_int"])


def test_a_policy_replanning_inside_a_block_keeps_its_history_a_model_step_apart(monkeypatch):
    """``eval.h=1`` replans at every env step; the latents it gives the IDM / BC head are still
    ``frame_skip`` env steps apart (z_{t-5}, z_t), clamped to the episode's first one; an ``h``
    that does not divide the frame skip is refused (one line, at config time too)."""
    import torch

    from envs.config import ConfigError
    from harness.config import apply_overrides, make_config
    from models.libero import BCModule, LiberoPolicy

    m = BCModule(**_kwargs(_model_cfg()))
    m.eval()
    seen = []
    monkeypatch.setattr(m, "encode", lambda obs, p: obs.float().reshape(1, 1).expand(1, D))
    monkeypatch.setattr(m, "act", lambda zh, task, blocks: (
        seen.append(zh[0, :, 0].tolist()), torch.zeros(1, blocks, 5, A))[1])
    pol = LiberoPolicy(m, h=1)
    pol.reset()
    for t in range(8):  # the "observation" is the env step, so each latent says its step
        assert pol(np.array([t]), np.zeros(P, np.float32), task=0).shape == (1, A)
    assert seen == [[0, 0], [0, 1], [0, 2], [0, 3], [0, 4], [0, 5], [1, 6], [2, 7]]
    seen.clear()
    pol = LiberoPolicy(m, h=5)
    for t in (0, 5, 10):
        assert pol(np.array([t]), np.zeros(P, np.float32), task=0).shape == (5, A)
    assert seen == [[0, 0], [0, 5], [5, 10]]
    for bad in (2, 10):
        with pytest.raises(ValueError, match="must divide"):
            LiberoPolicy(m, h=bad)
        with pytest.raises(ConfigError, match="must divide model.frame_skip"):
            apply_overrides(make_config("state", "libero_goal"), [f"eval.h={bad}"])
    assert apply_overrides(make_config("state", "libero_goal"), ["eval.h=1"]).eval.h == 1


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
def test_train_and_load_on_a_tiny_dataset(tmp_path, method):
    """Table 2's methods train through models.train like every method: checkpoints, metrics,
    summary, an atomic model.ckpt that load_module rebuilds alone."""
    from envs.libero_demos import episode_tasks
    from models.checkpoints import load_module
    from models.config import TrainConfig
    from models.train import train

    ds = _tiny_dataset(tmp_path / "ds")
    assert set(episode_tasks(ds)) == {0, 8}
    tcfg = TrainConfig(max_steps=3, batch_size=4, val_every=2, precision="32-true")
    cfg = _model_cfg()
    out = train(method, ds, tmp_path / "run", model=cfg, section=cfg, train=tcfg, seed=0)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["steps"] == 3 and json.loads((out / "status.json").read_text())["state"] \
        == "done"
    assert (out / "model.ckpt").exists() and (out / "checkpoints" / "last.ckpt").exists()
    assert (out / "metrics.csv").read_text().count("\n") >= 2
    assert summary["device"].startswith("cpu") and summary["train_samples"] > 0
    m = load_module(out)
    assert m.method == method and not m.training
    # the data's statistics travel with the weights
    assert float(m.action_std.mean()) != 1.0 and float(m.proprio_std.mean()) != 1.0
    assert train(method, ds, out, model=cfg, section=cfg, train=tcfg, seed=0) == out


def test_training_resumes_where_it_stopped(tmp_path, monkeypatch):
    """A Table 2 training interrupted at step 3 resumes from its checkpoint and ends with the
    weights of an uninterrupted run (models.train's guarantee, now Table 2's too)."""
    import torch

    from models.config import TrainConfig
    from models.libero import RWMLiberoModule
    from models.train import train

    ds = _tiny_dataset(tmp_path / "ds")
    cfg = _model_cfg()
    tcfg = TrainConfig(max_steps=5, batch_size=4, val_every=2, precision="32-true")
    full = train("rwm_libero", ds, tmp_path / "a", model=cfg, section=cfg, seed=0, train=tcfg)
    real = RWMLiberoModule.training_step

    def interrupted(self, batch, idx):
        if self.global_step == 3:
            raise KeyboardInterrupt
        return real(self, batch, idx)

    monkeypatch.setattr(RWMLiberoModule, "training_step", interrupted)
    with pytest.raises(KeyboardInterrupt):
        train("rwm_libero", ds, tmp_path / "b", model=cfg, section=cfg, seed=0, train=tcfg)
    assert not (tmp_path / "b" / "model.ckpt").exists()
    monkeypatch.setattr(RWMLiberoModule, "training_step", real)
    part = train("rwm_libero", ds, tmp_path / "b", model=cfg, section=cfg, seed=0, train=tcfg)
    a = torch.load(full / "model.ckpt", weights_only=False)["state_dict"]
    b = torch.load(part / "model.ckpt", weights_only=False)["state_dict"]
    assert json.loads((part / "summary.json").read_text())["segments"] == 2
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_offline_action_errors_say_what_the_delta_predictor_costs(tmp_path, monkeypatch):
    """``harness libero errors``: every trained model's first-block action error on its own
    validation segments; RWM's IDM on the true next latent beside it, and the displacement its
    delta predictor leaves unexplained (0, and the policy's error the IDM's, when the predictor
    is exact)."""
    from typer.testing import CliRunner

    from harness.cli import app
    from harness.libero import action_errors
    from models.config import TrainConfig
    from models.libero import RWMLiberoModule
    from models.train import train

    ds = _tiny_dataset(tmp_path / "ds")
    tcfg = TrainConfig(max_steps=3, batch_size=4, val_every=3, precision="32-true")
    cfg = _model_cfg()
    models = tmp_path / "runs" / "models"
    for method in ("rwm_libero", "bc_libero"):
        train(method, ds, models / f"libero_goal-{method}-s0-abc", model=cfg, section=cfg,
              train=tcfg, seed=0)
    rwm = action_errors(models / "libero_goal-rwm_libero-s0-abc")
    bc = action_errors(models / "libero_goal-bc_libero-s0-abc")
    assert rwm["segments"] == bc["segments"] > 0 and set(bc) < set(rwm)
    assert rwm["unexplained"] > 0 and rwm["policy"] != rwm["idm_true"]

    def exact(self, window, temb, steps):  # the true next latents, as if D were perfect
        return exact.next[:, :steps]

    real = RWMLiberoModule.action_errors

    def with_true_next(self, batch):
        z = self.encode(self.observations(batch), batch["proprio"])
        exact.next = z[:, self.cfg.history:]
        return real(self, batch)

    monkeypatch.setattr(RWMLiberoModule, "rollout", exact)
    monkeypatch.setattr(RWMLiberoModule, "action_errors", with_true_next)
    ideal = action_errors(models / "libero_goal-rwm_libero-s0-abc")
    assert ideal["unexplained"] == 0 and abs(ideal["policy"] - ideal["idm_true"]) < 1e-9
    monkeypatch.undo()
    res = CliRunner().invoke(app, ["libero", "errors", "--runs", str(tmp_path / "runs")])
    assert res.exit_code == 0, res.output
    lines = [x for x in res.output.splitlines() if x.startswith("libero_goal-")]
    assert [x.split(" | ")[1] for x in lines] == ["bc_libero", "rwm_libero"]
    assert f"{rwm['policy']:.4f}" in lines[1] and f"{rwm['unexplained']:.1%}" in lines[1]
    res = CliRunner().invoke(app, ["libero", "errors", "--runs", str(tmp_path / "none")])
    assert res.exit_code == 2 and "does not exist" in res.output
    res = CliRunner().invoke(app, ["libero", "errors", "--runs", str(tmp_path / "ds")])
    assert res.exit_code == 2 and "no trained Table 2 model" in res.output


# --- Table 2's config, keys and jobs ------------------------------------------------------------
def test_presets_and_overrides():
    from envs.config import ConfigError
    from harness.config import LIBERO_PRESETS, LiberoConfig, apply_overrides, make_config

    for p in LIBERO_PRESETS:
        cfg = make_config(p, "libero_goal")
        assert isinstance(cfg, LiberoConfig) and cfg.preset == p
        assert cfg.model.frame_skip % cfg.data.render_every == 0
    paper = make_config("paper", "libero_goal")
    assert paper.model.encoder == "vit_small" and paper.eval.episodes == 50
    assert paper.eval.max_steps == 600 and paper.data.resolution % 14 == 0
    quick = make_config("quick", "libero_goal")
    cfg = apply_overrides(quick, ["eval.episodes=3", "data.tasks=1,8", "model.lambda_delta=0.5"])
    assert cfg.eval.episodes == 3 and cfg.data.tasks == (1, 8) and cfg.model.lambda_delta == 0.5
    for bad, msg in (("eval.nope=1", "unknown key 'eval.nope'"), ("foo.x=1", "unknown config"),
                     ("eval.episodes=0", "eval.episodes"), ("data.tasks=11", "0..9"),
                     ("eval.train_seeds=0,0", "repeats 0"), ("rwm.segment=3", "rwm"),
                     ("noequals", "expected section.field=value")):
        with pytest.raises(ConfigError, match=msg):
            apply_overrides(quick, [bad])
    with pytest.raises(ConfigError, match="unknown preset 'huge' for libero_goal"):
        make_config("huge", "libero_goal")
    state = make_config("state", "libero_goal")  # the state variant: no frame drawn or read
    assert state.model.encoder == "mlp" and not state.data.render
    assert state.data.demos_per_task == 50 and state.eval.train_seeds == (0, 42, 3072)
    # a task solved 3 times in 4 is not given up after a few unlucky attempts (T3 was, at 0/3)
    assert state.data.give_up_after == 10 and quick.data.give_up_after == 3
    assert state.train.precision == quick.train.precision == "32-true"
    # the scripted T3 takes up to 590 steps (SCRIPT_VERSION 5): collected and evaluated at
    # LIBERO's 600; the state policies train 12,000 steps (under-trained at 3,000)
    assert state.data.max_steps == quick.data.max_steps == 600
    assert state.eval.max_steps == quick.eval.max_steps == 600
    assert state.train.max_steps == 12000


def test_the_state_variant_reads_states_not_frames():
    """``model.encoder=mlp``: the fused encoder reads the simulator's qpos (standardised on the
    training rows), the batches and the acting carry no frame; a pixel encoder on render-free
    demonstrations is refused before any work starts."""
    import torch

    from envs.config import ConfigError
    from harness.config import apply_overrides, check_cell, make_config
    from models.libero import MODULES, LiberoPolicy
    from models.methods import reads_frames

    torch.manual_seed(0)
    S = 41  # LIBERO-Goal's qpos
    cfg = _model_cfg(encoder="mlp", mlp_hidden=16)
    assert not reads_frames("rwm_libero", cfg) and reads_frames("rwm_libero", _model_cfg())
    for method in ("rwm_libero", "bc_libero"):
        m = MODULES[method](**_kwargs(cfg), probe_dim=S)
        assert not m.reads_frames
        F = K - 1 + L + 1
        batch = {"probe": torch.randn(B, F, S), "proprio": torch.randn(B, F, P),
                 "actions": torch.randn(B, L, 5 * A), "task": torch.randint(0, 10, (B,))}
        out = m.losses(batch)  # no "frames" in the batch
        assert torch.isfinite(out["loss"])
        out["loss"].backward()
        assert m.encoder.visual.net[0].weight.grad is not None
        m.eval()
        pol = LiberoPolicy(m, h=5)
        acts = pol(np.zeros(S, np.float64), np.zeros(P, np.float32), task=1)
        assert acts.shape == (5, A) and np.isfinite(acts).all()
    with pytest.raises(ValueError, match="probe-state size"):
        MODULES["rwm_libero"](**_kwargs(cfg))
    pixels_on_states = apply_overrides(make_config("state", "libero_goal"), ["model.encoder=cnn"])
    with pytest.raises(ConfigError, match="data.render=false collects none"):
        check_cell(pixels_on_states, "rwm_libero", "train")
    check_cell(pixels_on_states, "random", "eval")  # a reference row reads no frame either


def test_keys_change_only_what_they_should(tmp_path):
    from harness.config import apply_overrides, make_config
    from harness.runs import dataset_dir, eval_dir, model_dir

    base = make_config("quick", "libero_goal")
    ev = apply_overrides(base, ["eval.episodes=2"])
    tr = apply_overrides(base, ["train.lr=1e-3"])
    rt = apply_overrides(base, ["data.workers=1", "train.num_workers=2"])
    assert dataset_dir(base, tmp_path) == dataset_dir(tr, tmp_path) == dataset_dir(rt, tmp_path)
    assert dataset_dir(base, tmp_path).name.startswith("libero_goal-")
    assert model_dir(base, "rwm_libero", 0, tmp_path) == model_dir(ev, "rwm_libero", 0, tmp_path)
    assert model_dir(base, "rwm_libero", 0, tmp_path) == model_dir(rt, "rwm_libero", 0, tmp_path)
    assert model_dir(base, "rwm_libero", 0, tmp_path) != model_dir(tr, "rwm_libero", 0, tmp_path)
    assert eval_dir(base, "rwm_libero", 0, tmp_path) != eval_dir(ev, "rwm_libero", 0, tmp_path)
    assert eval_dir(base, "random", 0, tmp_path) == eval_dir(tr, "random", 0, tmp_path)
    assert eval_dir(base, "random", 0, tmp_path) != eval_dir(base, "scripted", 0, tmp_path)
    assert model_dir(base, "bc_libero", 0, tmp_path) != model_dir(base, "rwm_libero", 0,
                                                                  tmp_path)
    # the state variant's options leave the pixel keys as they were (render=true, no mlp_*)
    assert dataset_dir(base, tmp_path).name == "libero_goal-" + dataset_dir(
        base, tmp_path).name.split("-", 1)[1]
    mlp = apply_overrides(base, ["model.mlp_hidden=64"])
    assert model_dir(mlp, "rwm_libero", 0, tmp_path) == model_dir(base, "rwm_libero", 0, tmp_path)
    state = make_config("state", "libero_goal")
    wide = apply_overrides(state, ["model.mlp_hidden=64"])
    assert model_dir(wide, "rwm_libero", 0, tmp_path) != model_dir(state, "rwm_libero", 0,
                                                                   tmp_path)
    norender = apply_overrides(base, ["data.render=false"])
    assert dataset_dir(norender, tmp_path) != dataset_dir(base, tmp_path)


def test_reference_rows_are_not_evaluated_again_for_new_demonstrations(tmp_path, monkeypatch):
    """The floors read neither the demonstrations nor the script, the scripted ceiling only the
    script: new demonstrations (another count, the state variant, a new script version) keep
    their evaluations; the learned rows' change with them."""
    import harness.runs as runs
    from harness.config import apply_overrides, make_config
    from harness.runs import dataset_dir, eval_dir

    base = make_config("quick", "libero_goal")
    more = apply_overrides(base, ["data.demos_per_task=50", "data.render=false",
                                  "model.encoder=mlp"])
    assert dataset_dir(more, tmp_path) != dataset_dir(base, tmp_path)
    for ref in ("random", "noop", "scripted"):
        assert eval_dir(more, ref, 0, tmp_path) == eval_dir(base, ref, 0, tmp_path)
    assert eval_dir(more, "rwm_libero", 0, tmp_path) != eval_dir(base, "rwm_libero", 0, tmp_path)
    assert eval_dir(base, "random", 0, tmp_path) != eval_dir(base, "noop", 0, tmp_path)
    old = {m: eval_dir(base, m, 0, tmp_path) for m in ("random", "noop", "scripted")}
    demos = dataset_dir(base, tmp_path)
    monkeypatch.setattr(runs, "SCRIPT_VERSION", runs.SCRIPT_VERSION + 1)
    assert dataset_dir(base, tmp_path) != demos
    assert eval_dir(base, "scripted", 0, tmp_path) != old["scripted"]
    assert eval_dir(base, "random", 0, tmp_path) == old["random"]
    assert eval_dir(base, "noop", 0, tmp_path) == old["noop"]
    shorter = apply_overrides(base, ["eval.max_steps=100"])  # the protocol still keys them
    assert eval_dir(shorter, "random", 0, tmp_path) != old["random"]
    replan = apply_overrides(base, ["eval.h=1"])  # they act every step: h is the policies'
    for ref in ("random", "noop", "scripted"):
        assert eval_dir(replan, ref, 0, tmp_path) == eval_dir(base, ref, 0, tmp_path)
    assert eval_dir(replan, "bc_libero", 0, tmp_path) != eval_dir(base, "bc_libero", 0, tmp_path)


def test_a_command_for_other_training_seeds_reuses_the_reference_rows(tmp_path):
    """Running seeds one command at a time (``--set eval.train_seeds=42`` after seed 0) plans the
    floors and the ceiling in the same folders, so they are evaluated once (they train nothing and
    their episodes come from the eval seeds), while each seed trains its own models."""
    from harness.experiments import plan

    def folders(seeds):
        p = plan("table2", preset="state", runs=tmp_path,
                 overrides=[f"eval.train_seeds={seeds}"])
        return {(c.method, c.seed): c.folder for c in p.cells}

    first, later, all3 = folders("0"), folders("42"), folders("0,42,3072")
    for ref in ("random", "noop", "scripted"):
        assert later[(ref, 0)] == first[(ref, 0)] == all3[(ref, 0)]
        assert (ref, 42) not in later
    assert later[("rwm_libero", 42)] == all3[("rwm_libero", 42)] != first[("rwm_libero", 0)]
    t1 = plan("table1", preset="smoke", runs=tmp_path, envs=["tworoom"],
              overrides=["eval.train_seeds=42"])
    assert {c.seed for c in t1.cells if c.method in ("random", "noop")} == {0}
    assert {c.seed for c in t1.cells if c.method == "rwm"} == {42}


def test_table2_is_an_experiment_with_floors_and_a_ceiling(tmp_path):
    from envs.config import ConfigError
    from harness.experiments import NOT_COMPARABLE, experiment, plan

    spec = experiment("table2")
    assert spec.table == "table2" and spec.comparability == NOT_COMPARABLE
    p = plan("table2", preset="smoke", runs=tmp_path, overrides=["model.lambda_delta=0.5"])
    assert [c.id for c in p.cells] == [
        "libero_goal-rwm_libero-s0", "libero_goal-bc_libero-s0", "libero_goal-random-s0",
        "libero_goal-noop-s0", "libero_goal-scripted-s0"]
    kinds = [(j.kind, j.method) for j in p.jobs]
    assert kinds.count(("collect", "")) == 1  # one dataset for every row
    assert ("train", "rwm_libero") in kinds and ("train", "scripted") not in kinds
    ev = next(j for j in p.jobs if j.kind == "eval" and j.method == "rwm_libero")
    assert len(ev.deps) == 2 and all(c.cfg.model.lambda_delta == 0.5 for c in p.cells)
    assert p.out.name.startswith("table2-smoke-")
    for bad in (dict(envs=["pusht"]), dict(methods=["rwm"]), dict(preset="huge")):
        with pytest.raises(ConfigError):
            plan("table2", **{"preset": "smoke", "runs": tmp_path, **bad})


def test_table2_trains_through_the_scheduler(tmp_path):
    """Table 2's train job runs as every job: the scheduler, stages.train, models.train (the
    demonstrations placed where the collect job would write them)."""
    import shutil

    from harness.experiments import plan
    from harness.runs import dataset_dir
    from harness.scheduler import run_jobs
    from harness.stages import is_done

    p = plan("table2", preset="smoke", runs=tmp_path, methods=["bc_libero"])
    cfg = p.cells[0].cfg
    ds = _tiny_dataset(tmp_path / "tiny")
    shutil.copytree(ds.root, dataset_dir(cfg, tmp_path))
    train = [j for j in p.jobs if j.kind in ("collect", "train")]
    assert run_jobs(train, tmp_path, 0) == {}
    job = next(j for j in train if j.kind == "train")
    assert is_done("train", job.folder) and (job.folder / "metrics.csv").exists()


def test_eval_init_states_avoid_the_demonstrations():
    from harness.config import make_config
    from harness.libero import init_states

    cfg = make_config("quick", "libero_goal")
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
        res = CliRunner().invoke(app, ["config", "--env", "libero_goal", "--preset", "smoke"])
        assert res.exit_code == 0 and "model.lambda_delta" in res.output
        assert "eval.wait_steps" in res.output and "rwm.segment" not in res.output
        res = CliRunner().invoke(app, ["train", "--env", "libero_goal", "--method", "rwm",
                                       "--runs", str(tmp_path / "runs")])
        assert res.exit_code == 2 and "unknown method 'rwm' for libero_goal" in res.output
    finally:
        libero._check.cache_clear()


# --- with the simulator ----------------------------------------------------------------------
@pytest.mark.slow
@needs_libero
def test_table2_smoke_end_to_end(tmp_path):
    import pandas as pd

    from harness.experiments import NOT_COMPARABLE, plan, run

    out = run(plan("table2", preset="smoke", runs=tmp_path), tmp_path, workers=1)
    meta = json.loads((out / "meta.json").read_text())
    df = pd.read_parquet(out / "episodes.parquet")
    assert meta["experiment"] == "table2" and meta["comparability"] == NOT_COMPARABLE
    assert set(df["method"]) == {"rwm_libero", "bc_libero", "random", "noop", "scripted"}
    assert set(df["task"]) == {8}
    assert meta["demo_success"][0]["succeeded"] >= 1 and not meta["failures"]


@pytest.mark.slow
@needs_libero
def test_table2_state_variant_end_to_end(tmp_path):
    """``harness run table2 --preset state_smoke``: render-free demonstrations, the learned rows
    on LIBERO's qpos, the floors and the ceiling, one task."""
    import pandas as pd

    from envs.dataset import TrajectoryDataset
    from harness.experiments import plan, run

    out = run(plan("table2", preset="state_smoke", runs=tmp_path), tmp_path, workers=1)
    meta = json.loads((out / "meta.json").read_text())
    df = pd.read_parquet(out / "episodes.parquet")
    assert set(df["method"]) == {"rwm_libero", "bc_libero", "random", "noop", "scripted"}
    assert not meta["failures"]
    (data,) = {c["dataset"] for c in meta["cells"].values()}
    ds = TrajectoryDataset(tmp_path / data)
    assert not ds.has_frames and ds.probe_state.shape[1] == 41


def test_collection_progress_counts_demonstrations_as_the_workers_write_them(tmp_path):
    """The collection's bar counts demonstrations (a finished task as complete, a running one
    by its workers' counts), not only finished tasks (a task of the state preset takes
    minutes)."""
    from envs.files import atomic_write_text
    from envs.libero_demos import LiberoDataConfig, _progress, _progress_path

    cfg = LiberoDataConfig(tasks=(0, 1, 2), demos_per_task=5, attempts_per_task=9)
    assert _progress(tmp_path, cfg, {}) == (0, "0/3 tasks, 0 attempts")
    atomic_write_text(_progress_path(tmp_path / "shard-00001.arrow"),
                      json.dumps({"attempts": 4, "succeeded": 3}))
    done = {0: {"facts": {"attempts": 9, "succeeded": 2}}}  # gave up short of 5: complete
    assert _progress(tmp_path, cfg, done) == (5 + 3, "1/3 tasks, 13 attempts")
