"""The baselines: SIGReg, CEM, the LeWM predictor, and LeWM / GC-IDM end to end at the smoke
preset (train, plan through the evaluation protocol, reload)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from harness.config import make_config, to_dict
from harness.stages import evaluate

N, D, DIRS = 512, 16, 128  # SIGReg samples, dimension, directions
B, K, A, FS = 3, 3, 2, 5  # predictor batch, context, action dim, frame skip


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)


def _lewm(action_dim: int = A):
    from models.lewm import LeWMModule

    cfg = make_config("smoke", "tworoom")
    return LeWMModule(model=to_dict(cfg.model), lewm=to_dict(cfg.lewm), train=to_dict(cfg.train),
                      resolution=cfg.data.resolution, action_dim=action_dim, total_steps=10)


def test_sigreg_gaussian_small_collapsed_large():
    from models.lewm import sigreg

    g = torch.Generator().manual_seed(0)
    gauss = sigreg(torch.randn(N, D, generator=g), DIRS, g).item()
    const = sigreg(torch.zeros(N, D), DIRS, g).item()
    low_rank = torch.randn(N, 1, generator=g).expand(N, D) * 0.01  # collapsed to a line
    collapsed = sigreg(low_rank, DIRS, g).item()
    shifted = sigreg(torch.randn(N, D, generator=g) + 3.0, DIRS, g).item()
    assert gauss < 0.05 * const and gauss < 0.05 * collapsed and gauss < 0.05 * shifted
    assert gauss < 5.0  # O(1) for normal samples, O(N) for collapsed ones
    # leading dimensions are averaged: (T, N, D) gives the mean of the per-T statistics
    batch = torch.stack([torch.randn(N, D, generator=g), torch.zeros(N, D)])
    both = sigreg(batch, DIRS, g).item()
    assert 0.3 * const < both < 0.7 * const


def test_cem_finds_quadratic_minimum():
    from models.cem import cem

    nb, T, dim = 4, 3, 2
    g = torch.Generator().manual_seed(0)
    target = torch.rand(nb, T, dim, generator=g) * 2 - 1  # (nb, T, dim) in [-1, 1]
    calls = []

    def cost(cand):  # (nb, S, T, dim) -> (nb, S)
        calls.append(cand.shape)
        return ((cand - target[:, None]) ** 2).sum((-1, -2))

    best = cem(cost, nb, T, dim, samples=128, iters=20, topk=16, generator=g)
    assert best.shape == (nb, T, dim)
    assert len(calls) == 20 and calls[0] == (nb, 128, T, dim)  # one batched call per iteration
    assert (best - target).abs().max().item() < 0.05


def test_predictor_is_causal_and_rollout_batched():
    torch.manual_seed(0)
    m = _lewm().eval()
    for p in m.predictor.parameters():  # leave the zero init so the modulation matters
        p.data.normal_(0, 0.2)
    blk = m.block
    emb, act = torch.randn(B, K, m.mcfg.latent_dim), torch.randn(B, K, blk)
    with torch.no_grad():
        out = m.predict(emb, m.action_encoder(act))  # (B, K, D)
        emb2, act2 = emb.clone(), act.clone()
        emb2[:, -1] += 1.0
        act2[:, -1] += 1.0
        out2 = m.predict(emb2, m.action_encoder(act2))
    assert torch.allclose(out[:, :-1], out2[:, :-1], atol=1e-6)  # earlier outputs unchanged
    assert not torch.allclose(out[:, -1], out2[:, -1])  # the changed position does change
    # the rollout of a batch equals the rollouts of its members one by one
    T = 5
    z0, blocks = torch.randn(B, 1, m.mcfg.latent_dim), torch.randn(B, T, blk)
    with torch.no_grad():
        roll = m.rollout(z0, blocks)  # (B, T, D)
        one = torch.cat([m.rollout(z0[i: i + 1], blocks[i: i + 1]) for i in range(B)])
        # from two frames with the action of the first one
        two = m.rollout(torch.cat([z0, roll[:, :1]], 1), blocks[:, 1:], past_actions=blocks[:, :1])
    assert roll.shape == (B, T, m.mcfg.latent_dim)
    assert torch.allclose(roll, one, atol=1e-5)
    assert torch.allclose(two, roll[:, 1:], atol=1e-5)


def test_gcidm_remaining_horizon():
    from models.gcidm import GCIDMModule, gcidm_planner

    cfg = make_config("smoke", "tworoom")
    lewm = _lewm()
    mod = GCIDMModule(model=to_dict(cfg.model), gcidm=to_dict(cfg.gcidm),
                      train=to_dict(cfg.train), resolution=cfg.data.resolution, action_dim=A,
                      total_steps=10, lewm_hparams=dict(lewm.hparams))
    pl = gcidm_planner(mod, cfg.plan)
    assert pl.remaining(np.array([25, 23, 5, 1, 0, -7, 500])).tolist() == [5, 5, 1, 1, 1, 1, 10]
    assert not any(p.requires_grad for p in mod.lewm.parameters())
    mod.train()
    assert mod.training and not mod.lewm.training


@pytest.mark.parametrize("method", ["lewm", "gcidm"])
def test_train_and_evaluate_smoke(method, smoke_model, smoke_cfg, smoke_runs):
    import pandas as pd

    from envs.files import read_json

    run = smoke_model("tworoom", method)
    summary = read_json(run / "summary.json")
    key = "val/pred_mse" if method == "lewm" else "val/l_act"
    assert np.isfinite(summary[key])
    cfg = smoke_cfg("tworoom")
    out = evaluate(cfg, method, 0, smoke_runs)
    df = pd.read_parquet(out / "episodes.parquet")
    assert len(df) == cfg.eval.episodes * len(cfg.eval.eval_seeds)
    assert set(df.method) == {method} and df.success.dtype == bool
    assert df.episode.tolist() == list(range(cfg.eval.episodes))


def test_gcidm_checkpoint_is_self_contained(smoke_model, tmp_path):
    import shutil

    from models.checkpoints import load_module

    lewm_run = smoke_model("tworoom", "lewm")
    run = smoke_model("tworoom", "gcidm")
    alone = tmp_path / "gcidm"  # the GC-IDM run folder alone, without the LeWM run beside it
    alone.mkdir()
    for name in ("config.json", "model.ckpt"):
        shutil.copy(run / name, alone / name)
    mod = load_module(alone)
    assert mod.method == "gcidm" and not mod.lewm.training
    lewm = load_module(lewm_run)
    ref = lewm.state_dict()
    for k, v in mod.lewm.state_dict().items():
        assert torch.equal(v, ref[k]), k
    res = int(mod.resolution)
    frames = torch.randint(0, 255, (2, res, res, 3), dtype=torch.uint8)
    assert torch.allclose(mod.encode(frames), lewm.encode_emb(frames))


def test_gcidm_embeds_each_frame_once_and_trains_on_the_same_embeddings(smoke_model, smoke_cfg,
                                                                          smoke_runs):
    """GC-IDM's frozen encoder embeds every frame its samples read once: its batches carry rows,
    not frames, and its losses are those of encoding each batch's frames."""
    from harness.stages import open_dataset
    from models.checkpoints import load_module
    from models.gcidm import GCIDMModule
    from models.train import data_module

    lewm_run = smoke_model("tworoom", "lewm")
    cfg = smoke_cfg("tworoom")
    ds = open_dataset(cfg, smoke_runs, verify=False)
    dm = data_module("gcidm", ds, model=cfg.model, section=cfg.gcidm, train=cfg.train, seed=0)
    batch = dm.train_set.batch(np.arange(min(8, len(dm.train_set))))
    assert not dm.frames and "frames" not in batch
    lewm = load_module(lewm_run)
    kwargs = dict(model=to_dict(cfg.model), gcidm=to_dict(cfg.gcidm), train=to_dict(cfg.train),
                  resolution=ds.resolution, action_dim=ds.action_dim, total_steps=10)
    mod = GCIDMModule.for_training(kwargs, trains_on=str(lewm_run), dm=dm)
    read = np.unique(np.concatenate([dm.view.frame_rows(a).ravel()
                                     for a in (dm.train_anchors, dm.val_anchors)]))
    assert torch.isfinite(mod._table[read]).all()  # every frame a sample reads, embedded
    with_frames = {**batch, "frames": torch.from_numpy(ds.pixels(batch["rows"].numpy()))}
    looked_up = mod.losses(batch, torch.Generator().manual_seed(3))
    encoded = mod.losses(with_frames, torch.Generator().manual_seed(3))
    assert torch.allclose(looked_up["pred"], encoded["pred"], atol=1e-5)
    assert torch.allclose(looked_up["total"], encoded["total"], atol=1e-6)
    assert not torch.equal(mod.embed_batch(batch), torch.zeros_like(mod.embed_batch(batch)))
    frames = torch.from_numpy(ds.pixels(batch["rows"][:1].numpy()))
    assert torch.allclose(mod.embed_batch(batch)[:1], lewm.encode_emb(frames), atol=1e-5)
    assert "_table" not in " ".join(mod.state_dict())  # in memory only, never in a checkpoint
