"""Tests of the frozen-encoder probes (probes/): the probe's R^2 on known encoders, the episode
split, the index construction of the constructed pair types, the state -> full-state mapping of
every env, the smoke end-to-end probe (parquet + decoding strip, cached features) and the CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from probes import features as F
from probes.config import ProbeConfig
from probes.probe import evaluate_probe, fit_probe, r2_score

torch.set_num_threads(1)

N, Q = 4000, 3  # synthetic samples, state dims
FS, L = 2, 3  # frame skip, segment of the fake dataset
EP_LENS = (12, 9)  # rows per fake episode


def _states(n: int = N, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.uniform([0, 0, 0], [500, 200, 2 * np.pi], (n, Q)).astype(np.float32)


# --- the probe ----------------------------------------------------------------------------------
def test_identity_encoder_r2_near_one():
    s = _states()
    z = s + np.random.default_rng(1).normal(0, 1e-3, s.shape).astype(np.float32)
    cut = 3 * N // 4
    p = fit_probe(z[:cut], s[:cut], ProbeConfig(epochs=3, hidden=64, batch_size=32), seed=0)
    r = evaluate_probe(p, z[cut:], s[cut:])
    assert r.r2 > 0.97 and r.pooled > 0.97 and min(r.per_dim) > 0.95, r
    assert r.n == N - cut


def test_constant_encoder_r2_near_zero():
    s = _states()
    z = np.ones((N, 8), np.float32)
    cut = 3 * N // 4
    p = fit_probe(z[:cut], s[:cut], ProbeConfig(epochs=1, hidden=64, batch_size=32), seed=0)
    r = evaluate_probe(p, z[cut:], s[cut:])
    assert r.r2 <= 0.05 and r.pooled <= 0.05 and max(r.per_dim) <= 0.05, r
    assert r.r2 > -0.05  # it predicts the training mean, not garbage


def test_r2_score_definitions():
    y = _states(100)
    assert r2_score(y, y).r2 == pytest.approx(1.0)
    mean = np.broadcast_to(y.mean(0), y.shape)
    assert r2_score(y, mean).r2 == pytest.approx(0.0, abs=1e-9)
    y2 = y.copy()
    y2[:, 1] = 7.0  # a constant target dimension has no R^2 and is left out of the average
    r = r2_score(y2, y2 + np.array([0, 0, 1], np.float32))
    assert np.isnan(r.per_dim[1]) and r.per_dim[0] == pytest.approx(1.0)
    assert r.r2 == pytest.approx(np.nanmean(r.per_dim))


def test_probe_is_deterministic():
    s = _states(500)
    cfg = ProbeConfig(epochs=1, hidden=16, batch_size=64)
    a = fit_probe(s, s, cfg, seed=3).predict(s[:10])
    b = fit_probe(s, s, cfg, seed=3).predict(s[:10])
    np.testing.assert_array_equal(a, b)


# --- the index of the constructed pair types ------------------------------------------------------
def _fake_bounds():
    first, last = [], []
    start = 0
    for n in EP_LENS:
        first += [start] * n
        last += [start + n - 1] * n
        start += n
    episode = np.repeat(np.arange(len(EP_LENS)), EP_LENS)
    return np.array(first), np.array(last), episode


@pytest.mark.parametrize("all_rows", [True, False])
def test_index_construction(all_rows):
    first, last, episode = _fake_bounds()
    ix = F.build_index(first, last, FS, L, all_rows=all_rows)
    r = np.arange(len(first))
    expect = r if all_rows else r[(r - first) % FS == 0]
    np.testing.assert_array_equal(ix.rows, expect)
    assert (ix.fidx[ix.rows] == np.arange(len(ix.rows))).all()
    # consecutive model steps: r, r + FS in one episode, every such pair
    pr = ix.rows[ix.pairs]
    assert (pr[:, 1] - pr[:, 0] == FS).all() and (episode[pr[:, 0]] == episode[pr[:, 1]]).all()
    assert len(pr) == sum(1 for x in expect if x + FS <= last[x])
    # segments: anchors t with u = t + L*FS in the same episode; points every FS rows
    sr = ix.rows[ix.segments]
    assert sr.shape[1] == L + 1
    assert (np.diff(sr, axis=1) == FS).all() and (sr[:, -1] <= last[sr[:, 0]]).all()
    assert len(sr) == sum(1 for x in expect if x + L * FS <= last[x])

    states, pairs = F.pair_sets(ix)
    z = states["z"]
    assert (z.seg == -1).all() and (z.rows == ix.rows).all()
    zt = states["z_tilde"]
    assert ((zt.pos >= 1) & (zt.pos <= L - 1)).all() and len(zt) == len(sr) * (L - 1)
    np.testing.assert_array_equal(zt.rows, sr[zt.seg, 0] + zt.pos * FS)

    zz = pairs["z_z"]
    assert (zz.left.seg == -1).all() and (zz.right.seg == -1).all()
    np.testing.assert_array_equal(zz.right.rows - zz.left.rows, np.full(len(zz), FS))
    # (z_t, z~_{t+1}): left encoded, right an interior constructed point of a segment that
    # contains both rows; the target is the block at the left row
    zc = pairs["z_ztilde"]
    assert len(zc) == len(sr) * (L - 1)
    assert (zc.left.seg == -1).all() and (zc.right.seg >= 0).all()
    assert ((zc.right.pos >= 1) & (zc.right.pos <= L - 1)).all()
    np.testing.assert_array_equal(zc.right.rows, sr[zc.right.seg, zc.right.pos])
    np.testing.assert_array_equal(zc.left.rows, sr[zc.right.seg, zc.right.pos - 1])
    np.testing.assert_array_equal(zc.target_rows, zc.left.rows)
    # (z~_t, z~_{t+1}): both interior points of the same segment, consecutive
    cc = pairs["ztilde_ztilde"]
    assert len(cc) == len(sr) * (L - 2)
    assert (cc.left.seg == cc.right.seg).all() and (cc.left.seg >= 0).all()
    assert (cc.right.pos - cc.left.pos == 1).all()
    assert (cc.left.pos >= 1).all() and (cc.right.pos <= L - 1).all()
    np.testing.assert_array_equal(cc.left.rows, sr[cc.left.seg, cc.left.pos])

    # the features: z = (row, row^2); a constructed point is the chord (linear in alpha) and
    # so differs from the encoding of its row in the second coordinate
    zfeat = np.stack([ix.rows, ix.rows.astype(float) ** 2], 1).astype(np.float32)
    feats = F.Features(ix, zfeat, F.constructed_points(zfeat, ix))
    assert feats.ztilde.shape == (len(sr), L - 1, 2)
    g = feats.gather(zt)
    np.testing.assert_allclose(g[:, 0], zt.rows)  # alpha_i = i / L
    t, u = sr[zt.seg, 0].astype(float), sr[zt.seg, -1].astype(float)
    a = zt.pos / L
    np.testing.assert_allclose(g[:, 1], (1 - a) * t**2 + a * u**2, rtol=1e-5)
    np.testing.assert_allclose(feats.gather(z)[:, 1], ix.rows.astype(float) ** 2)
    gp = feats.gather_pairs(zc)
    np.testing.assert_allclose(gp[:, 1], zc.left.rows.astype(float) ** 2)  # encoded left
    assert gp.shape == (len(zc), 4)
    # the action block between model steps r and r + FS
    action = (np.arange(len(first))[:, None] * 10 + np.arange(2)[None, :]).astype(np.float32)
    blocks = F.action_blocks(action, zz.target_rows, FS)
    assert blocks.shape == (len(zz), FS * 2)
    np.testing.assert_array_equal(blocks[:, 2], action[zz.target_rows + 1, 0])


# --- the dataset side: episode split and state mapping ------------------------------------------
def test_episode_split_disjoint(smoke_dataset):
    ds = smoke_dataset("tworoom")
    train, val = ds.episode_split(0.2, seed=0)
    assert len(val) >= 1 and len(train) >= 1
    assert not set(train) & set(val) and set(train) | set(val) == set(ds.episodes)
    ix = F.build_index(ds.ep_first, ds.ep_last, 5, 3)
    states, pairs = F.pair_sets(ix)
    for pts in [*states.values(), *(p.left for p in pairs.values()),
                *(p.right for p in pairs.values())]:
        tr, va = np.isin(ds.episode[pts.rows], train), np.isin(ds.episode[pts.rows], val)
        assert not (tr & va).any() and (tr | va).all()
    for p in pairs.values():  # a pair never straddles two episodes
        assert (ds.episode[p.left.rows] == ds.episode[p.right.rows]).all()


@pytest.mark.parametrize("env_name", ["pusht", "tworoom", "reacher", "cube"])
def test_to_full_state_round_trip(env_name):
    """A probe state mapped to a full state and set in the simulator reads back as itself."""
    from envs import make_env
    from probes.decode import to_full_state

    env = make_env(env_name, resolution=32)
    try:
        env.reset(seed=1)
        base = env.get_state()
        want = env.probe_state().copy()
        env.reset(seed=2)  # another configuration: base must not leak through
        other = env.get_state()
        ref = np.stack([base, other]) if env_name == "cube" else None
        full = to_full_state(env_name, want, other, env=env, ref_states=ref)
        assert full.shape == base.shape
        env.set_state(full)
        np.testing.assert_allclose(env.probe_state(), want, atol=1e-6)
        assert env.render().shape == (32, 32, 3)
    finally:
        env.close()


# --- end to end ----------------------------------------------------------------------------------
def test_probe_end_to_end(smoke_cfg, smoke_runs, smoke_model, monkeypatch):
    import pandas as pd

    from harness.stages import probe

    smoke_model("tworoom", "rwm")
    folder = probe(smoke_cfg("tworoom"), "rwm", 0, smoke_runs)
    df = pd.read_parquet(folder / "probes.parquet")
    got = set(zip(df.probe, df.eval_on, df.split))
    want = {("state", e, s) for e in F.STATE_SETS for s in ("train", "val")} | \
        {("action", e, s) for e in F.ACTION_SETS for s in ("train", "val")}
    assert got == want and len(df) == len(want)
    for col in ("env", "method", "train_seed", "r2", "r2_per_dim", "n", "config_hash",
                "git_commit", "device"):
        assert col in df.columns
    assert (df.env == "tworoom").all() and (df.method == "rwm").all()
    assert (df.n > 0).all() and np.isfinite(df.r2).all()
    assert df.device.iloc[0].startswith("cpu")
    assert set(json.loads(df.r2_per_dim.iloc[0])) == {"agent_x", "agent_y"}
    act = json.loads(df[df.probe == "action"].r2_per_dim.iloc[0])
    assert len(act) == 5 * 2  # frame_skip x action_dim
    assert folder.name.endswith(df.config_hash.iloc[0]) and (folder / "decode.png").exists()
    from PIL import Image

    img = np.asarray(Image.open(folder / "decode.png"))
    assert img.ndim == 3 and img.shape[0] > 0 and (img == (40, 170, 60)).all(-1).any()  # green

    # cached: features are never encoded again, neither for a rerun nor for a new probe config
    def boom(*a, **k):
        raise AssertionError("features were re-encoded")

    monkeypatch.setattr(F, "encode_rows", boom)
    assert probe(smoke_cfg("tworoom"), "rwm", 0, smoke_runs) == folder
    other = probe(smoke_cfg("tworoom", "probe.hidden=8"), "rwm", 0, smoke_runs)
    odf = pd.read_parquet(other / "probes.parquet")
    assert other != folder and (odf.hidden == 8).all()
    assert odf.config_hash.iloc[0] != df.config_hash.iloc[0]


def test_probes_experiment_writes_results(smoke_runs):
    import pandas as pd

    from envs.files import read_json
    from harness.experiments import plan, run

    p = plan("probes", preset="smoke", runs=smoke_runs, envs=["tworoom"])
    assert {c.method for c in p.cells} == {"rwm", "lewm"} and p.seeds == [0]
    out = run(p, smoke_runs, workers=0)
    df = pd.read_parquet(out / "probes.parquet")
    assert set(df.method) == {"rwm", "lewm"} and set(df.cell) == {"tworoom-rwm-s0",
                                                                  "tworoom-lewm-s0"}
    meta = read_json(out / "meta.json")
    assert meta["experiment"] == "probes" and meta["failures"] == {}
    assert (out / meta["cells"]["tworoom-rwm-s0"]["strip"]).exists()
    assert out.parent == smoke_runs / "results" and out.name.startswith("probes-smoke-")


# --- the CLI -------------------------------------------------------------------------------------
@pytest.mark.parametrize("args,needle", [
    (["--env", "nowhere"], "unknown env"),
    (["--env", "tworoom", "--method", "gcidm"], "unknown method 'gcidm' for probes"),
    (["--env", "tworoom", "--set", "probe.nope=1"], "unknown key"),
])
def test_cli_bad_input_exits_2(args, needle, tmp_path):
    from typer.testing import CliRunner

    from harness.cli import app

    res = CliRunner().invoke(app, ["probe", "--preset", "smoke", "--runs", str(tmp_path), *args])
    assert res.exit_code == 2, res.output
    text = res.output  # stdout and stderr together
    lines = [ln for ln in text.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:") and needle in lines[0], text
    assert "Traceback" not in text
