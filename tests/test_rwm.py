"""RWM: construction, the three losses by hand, switches, anti-collapse, training and resume."""

import numpy as np
import pytest
import torch

from models.rwm import IDM, construct, idm_windows, rwm_losses

B, K, L, D, A = 2, 2, 3, 4, 6  # batch, history, segment, latent, action block


def test_construction_endpoints_and_schedule():
    torch.manual_seed(0)  # unseeded, a value near 0 can fail allclose's default atol
    z_t, z_u = torch.randn(B, D), torch.randn(B, D)
    path = construct(z_t, z_u, L)  # (B, L+1, D)
    assert torch.allclose(path[:, 0], z_t) and torch.allclose(path[:, -1], z_u)
    for i in range(L + 1):
        a = i / L
        assert torch.allclose(path[:, i], (1 - a) * z_t + a * z_u)


def test_idm_windows_history():
    seq = torch.arange(K - 1 + L + 1).float()[None, :, None].expand(1, -1, 1)  # values = index
    hist, nxt = idm_windows(seq, K)
    assert hist.shape == (1, L, K, 1) and nxt.shape == (1, L, 1)
    for i in range(L):  # step i sees positions i..i+K-1 and the next one
        assert hist[0, i, :, 0].tolist() == list(range(i, i + K))
        assert nxt[0, i, 0].item() == i + K


class LinearIDM(IDM):
    """An IDM whose output is a fixed linear map, for hand computation."""

    def __init__(self):
        super().__init__(D, K, A)
        self.W = torch.randn((K + 1) * D, A)

    def forward(self, hist, nxt):
        return torch.cat([hist.flatten(-2), nxt], -1) @ self.W


def test_losses_by_hand():
    torch.manual_seed(0)
    z = torch.randn(B, K - 1 + L + 1, D)
    acts = torch.randn(B, L, A)
    idm = LinearIDM()
    out = rwm_losses(z, acts, idm, history=K, lambda_enc=0.5, lambda_consist=2.0)
    seg = z[:, K - 1:]
    path = torch.stack([(1 - i / L) * seg[:, 0] + i / L * seg[:, -1] for i in range(L + 1)], 1)
    ext = torch.cat([z[:, :K - 1], path], 1)
    l_int = l_enc = 0.0
    for i in range(L):
        xc = torch.cat([ext[:, i:i + K].flatten(1), ext[:, i + K]], -1)
        xe = torch.cat([z[:, i:i + K].flatten(1), z[:, i + K]], -1)
        l_int += ((xc @ idm.W - acts[:, i]) ** 2).mean() / L
        l_enc += ((xe @ idm.W - acts[:, i]) ** 2).mean() / L
    l_con = sum(((path[:, i] - seg[:, i]) ** 2).mean() for i in range(1, L)) / (L - 1)
    assert torch.allclose(out.int, l_int, atol=1e-5)
    assert torch.allclose(out.enc, l_enc, atol=1e-5)
    assert torch.allclose(out.consist, l_con, atol=1e-5)
    assert torch.allclose(out.total, l_int + 0.5 * l_enc + 2.0 * l_con, atol=1e-5)


@pytest.mark.parametrize("term", ["int", "enc", "consist"])
def test_switching_a_term_off_removes_its_gradient(term):
    torch.manual_seed(0)
    z = torch.randn(B, K - 1 + L + 1, D, requires_grad=True)
    acts = torch.randn(B, L, A)
    idm = IDM(D, K, A, hidden=8)
    flags = {"use_int": term == "int", "use_enc": term == "enc", "use_consist": term == "consist"}
    out = rwm_losses(z, acts, idm, history=K, **flags)
    out.total.backward()
    g = z.grad.clone()
    assert g.abs().sum() > 0
    if term == "consist":  # only the interior encodings and the endpoints get a gradient
        assert all(p.grad is None or p.grad.abs().sum() == 0 for p in idm.parameters())
    if term == "int":  # interior encodings of the segment do not enter L_int
        assert g[:, K:-1].abs().sum() == 0
    # all terms off except this one: the total equals that term
    assert torch.allclose(out.total, getattr(out, term))


def test_constant_encoder_cannot_drive_l_int_down():
    """The paper's anti-collapse argument: identical latents cannot explain different actions,
    so L_int stays at the action variance, while informative latents fit."""
    torch.manual_seed(0)
    n = 256
    acts = torch.randn(n, L, A)
    informative = torch.cat([torch.zeros(n, K - 1, D), torch.cumsum(
        torch.cat([torch.zeros(n, 1, D), acts[..., :D]], 1), 1)], 1)  # z moves by the action
    results = {}
    for name, z in (("constant", torch.ones(n, K - 1 + L + 1, D)), ("informative", informative)):
        idm = IDM(D, K, A, hidden=64)
        opt = torch.optim.Adam(idm.parameters(), 1e-2)
        for _ in range(300):
            loss = rwm_losses(z, acts, idm, history=K, use_enc=False, use_consist=False).int
            opt.zero_grad()
            loss.backward()
            opt.step()
        results[name] = loss.item()
    assert results["constant"] > 0.9 * acts.var().item()
    assert results["informative"] < 0.5 * results["constant"]


def test_smoke_training_lowers_loss_and_logs_r2(smoke_model):
    import pandas as pd

    from envs.files import read_json

    run = smoke_model("tworoom", "rwm")
    summ = read_json(run / "summary.json")
    for k in ("val/l_int", "val/l_enc", "val/l_consist", "val/r2_enc", "val/r2_int"):
        assert k in summ and np.isfinite(summ[k])
    m = pd.read_csv(run / "metrics.csv")
    loss = m["train/loss"].dropna().to_numpy()
    assert loss[-3:].mean() < loss[:3].mean()


def _train(cfg, ds, out):
    from models.train import train

    return train("rwm", ds, out, model=cfg.model, section=cfg.rwm, train=cfg.train, seed=0)


def test_resume_continues_step_count(tmp_path, smoke_cfg, smoke_dataset, monkeypatch):
    from envs.files import read_json
    from models.lit import RWMModule

    cfg = smoke_cfg("tworoom")
    ds = smoke_dataset("tworoom")
    real = RWMModule.training_step

    def interrupted(self, batch, idx):
        if self.global_step == 6:
            raise KeyboardInterrupt
        return real(self, batch, idx)

    monkeypatch.setattr(RWMModule, "training_step", interrupted)
    with pytest.raises(KeyboardInterrupt):
        _train(cfg, ds, tmp_path / "run")
    assert (tmp_path / "run" / "checkpoints").exists()
    assert not (tmp_path / "run" / "model.ckpt").exists()
    monkeypatch.setattr(RWMModule, "training_step", real)
    _train(cfg, ds, tmp_path / "run")
    summ = read_json(tmp_path / "run" / "summary.json")
    assert summ["steps"] == cfg.train.max_steps
    assert read_json(tmp_path / "run" / "status.json")["state"] == "done"
    ck = torch.load(tmp_path / "run" / "model.ckpt", weights_only=False, map_location="cpu")
    assert ck["global_step"] == cfg.train.max_steps


def test_nan_loss_is_recorded_as_failed(tmp_path, smoke_cfg, smoke_dataset):
    from envs.files import read_json
    from models.train import TrainingFailed

    cfg = smoke_cfg("tworoom", "train.lr=1e30", "train.grad_clip=0")
    ds = smoke_dataset("tworoom")
    with pytest.raises(TrainingFailed, match="diverged|failed|non-finite"):
        _train(cfg, ds, tmp_path / "run")
    assert read_json(tmp_path / "run" / "status.json")["state"] == "failed"
    with pytest.raises(TrainingFailed, match="failed before"):
        _train(cfg, ds, tmp_path / "run")


def test_checkpoint_stores_its_config_and_loads_without_the_harness(smoke_model):
    """A run folder's model loads with ``models`` alone, its sections validated on load."""
    from conftest import run_python

    run = smoke_model("tworoom", "rwm")
    ck = torch.load(run / "model.ckpt", weights_only=False, map_location="cpu")
    hp = ck["hyper_parameters"]
    assert set(hp) >= {"model", "rwm", "train"} and hp["rwm"]["segment"] == 3
    assert "sigreg_weight" not in hp["rwm"] and "lambda_enc" not in hp["model"]
    code = ("import sys; from models.checkpoints import load_module; "
            f"m = load_module({str(run)!r}); "
            "print(type(m).__name__, m.cfg.segment, "
            "sorted(k for k in sys.modules if k.split('.')[0] in ('harness', 'sweeps', "
            "'reports')))")
    out = run_python(code)
    assert out.split() == ["RWMModule", "3", "[]"], out


def test_paths_of_per_sample_length():
    from models.rwm import construct_to

    B, L, D = 3, 4, 2
    seg = torch.arange(B * (L + 1) * D, dtype=torch.float32).reshape(B, L + 1, D)
    lengths = torch.tensor([4, 2, 1])
    path = construct_to(seg, lengths)
    torch.testing.assert_close(path[0], construct(seg[:1, 0], seg[:1, 4], 4)[0])
    torch.testing.assert_close(path[1, :3], construct(seg[1:2, 0], seg[1:2, 2], 2)[0])
    torch.testing.assert_close(path[1, 3:], seg[1, 2].expand(2, D))  # held at its endpoint
    torch.testing.assert_close(path[2, 1], seg[2, 1])


def test_variable_lengths_mask_the_steps_beyond_each_path():
    torch.manual_seed(0)
    B, L, D, A = 4, 3, 5, 2
    idm = IDM(D, K, A, hidden=16)
    z = torch.randn(B, K - 1 + L + 1, D)
    acts = torch.randn(B, L, A)
    full = rwm_losses(z, acts, idm, history=K, lengths=torch.full((B,), L))
    fixed = rwm_losses(z, acts, idm, history=K)
    torch.testing.assert_close(full.int, fixed.int)  # length L everywhere: the fixed loss
    torch.testing.assert_close(full.consist, fixed.consist)
    short = rwm_losses(z, acts, idm, history=K, lengths=torch.full((B,), 1))
    # one-step paths end at z_{t+1}: L_int is the IDM on the first encoded step only
    first = ((fixed.pred_enc[:, 0] - acts[:, 0]) ** 2).mean()
    torch.testing.assert_close(short.int, first)
    assert short.consist == 0


def test_linear_state_probe_measures_what_the_latent_keeps():
    from models.lit import LinearStateProbe

    g = torch.Generator().manual_seed(0)
    s = torch.stack([torch.rand(2000, generator=g) * 10,
                     (torch.rand(2000, generator=g) * 2 - 1) * torch.pi], 1).double()  # x, angle
    good = torch.stack([s[:, 0], torch.cos(s[:, 1]), torch.sin(s[:, 1])], 1).float()
    probe = LinearStateProbe(angles=(1,))
    probe.update(good @ torch.randn(3, 8, generator=g), s)  # a linear image of the state
    out = probe.compute()
    assert out["val/state_r2"] > 0.99 and out["val/angle_rmse"] < 0.05
    probe.reset()
    probe.update(torch.randn(2000, 8, generator=g), s)  # nothing of the state
    out = probe.compute()
    assert out["val/state_r2"] < 0.05 and out["val/angle_rmse"] > 1.0
