"""Scale-out on the CPU at tiny sizes: data-parallel training (``train.devices=2``, Lightning
DDP over gloo), the scheduler's GPU per worker (a fake list of visible GPUs), the devices
checked before work starts, the optional loggers (tensorboard event files, wandb offline)."""

from __future__ import annotations

import json
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context

import numpy as np
import pytest
import torch
from pool_helpers import env_after
from typer.testing import CliRunner

from harness.cli import app
from harness.scheduler import _init_worker, visible_gpus, worker_gpus
from models.data import EpochShuffle

N, BS = 50, 4


def test_epoch_shuffle_shards_each_step_across_ranks():
    """With world=2 a step takes 2 x batch_size indices of the one-process permutation and each
    rank its half: together they see what one process with twice the batch would."""
    one = list(EpochShuffle(N, 2 * BS, seed=3))
    ranks = [list(EpochShuffle(N, BS, seed=3, rank=r, world=2)) for r in (0, 1)]
    assert len(ranks[0]) == len(ranks[1]) == len(one) == N // (2 * BS)
    for step, (a, b) in enumerate(zip(*ranks)):
        assert len(a) == len(b) == BS and not set(a) & set(b)
        assert a + b == one[step]
    assert len(EpochShuffle(N, BS, seed=3, rank=1, world=2)) == N // (2 * BS)
    assert list(EpochShuffle(N, BS, seed=3)) == list(EpochShuffle(N, BS, seed=3, world=1))


def test_worker_gpus():
    four = ["0", "1", "2", "3"]
    assert worker_gpus(four, 2) == ["0", "1"]
    assert worker_gpus(["0", "1"], 4) == ["0", "1", "0", "1"]  # more workers: shared
    assert worker_gpus(four, 2, per_worker=2) == ["0,1", "2,3"]
    assert worker_gpus(four, 3, per_worker=3) == ["0,1,2"] * 3
    assert worker_gpus(["7"], 2) == [None, None]  # one GPU: every worker sees it
    assert worker_gpus([], 2) == [None, None]
    assert worker_gpus(["0", "1"], 2, per_worker=4) == [None, None]


def test_visible_gpus_follow_cuda_visible_devices(monkeypatch):
    for env, want in (("2,3", ["2", "3"]), ("0,-1,2", ["0"]), ("", []),
                      ("GPU-a1b2, GPU-c3d4", ["GPU-a1b2", "GPU-c3d4"])):
        monkeypatch.setenv("CUDA_VISIBLE_DEVICES", env)
        assert visible_gpus() == want


def test_each_pool_worker_gets_its_own_gpu():
    """The scheduler's pool with 2 workers and a fake pair of visible GPUs: each worker's
    ``CUDA_VISIBLE_DEVICES`` names its own."""
    ctx = get_context("spawn")
    slots = worker_gpus(["0", "1"], 2)
    with ProcessPoolExecutor(2, mp_context=ctx, initializer=_init_worker,
                             initargs=(slots, ctx.Value("i", 0))) as pool:
        seen = list(pool.map(env_after, ["CUDA_VISIBLE_DEVICES"] * 2))
    assert sorted(seen) == ["0", "1"]


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has a GPU")
def test_a_gpu_training_without_a_gpu_is_one_line(tmp_path):
    res = CliRunner().invoke(app, ["train", "--env", "tworoom", "--preset", "smoke", "--runs",
                                   str(tmp_path), "--set", "train.accelerator=gpu"])
    assert res.exit_code == 2, res.output
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert lines == ["error: train.accelerator=gpu: no CUDA GPU visible on this machine "
                     "(train.accelerator=cpu or auto trains on the CPU)"], lines
    assert not (tmp_path / "datasets").exists()  # checked before any work starts


def _train(cfg, ds, out, **over):
    from models.train import train

    t = cfg.train.model_copy(update=over)
    return train("rwm", ds, out, model=cfg.model, section=cfg.rwm, train=t, seed=0)


@pytest.mark.slow
def test_ddp_with_two_cpu_processes(tmp_path, smoke_cfg, smoke_dataset):
    """``train.accelerator=cpu train.devices=2``: Lightning's DDPStrategy over gloo, two
    processes; the run folder is complete and written once, the model loads and its weights
    are finite (about 40 s: two fresh interpreters)."""
    from envs.files import read_json
    from models.checkpoints import load_module

    cfg, ds = smoke_cfg("tworoom"), smoke_dataset("tworoom")
    out = _train(cfg, ds, tmp_path / "run", accelerator="cpu", devices=2, strategy="ddp")
    summ = read_json(out / "summary.json")
    assert summ["devices"] == 2 and summ["steps"] == cfg.train.max_steps
    assert summ["device_type"] == "cpu"
    assert read_json(out / "status.json")["state"] == "done"
    module = load_module(out)
    assert all(torch.isfinite(p).all() for p in module.parameters())
    import pandas as pd

    m = pd.read_csv(out / "metrics.csv")
    assert m["step"].is_monotonic_increasing and "val/l_int" in m
    assert not list(out.glob("*.tmp*")) and not list((out / "checkpoints").glob("*.tmp*"))


def _tiny(cfg):
    return dict(max_steps=4, val_every=2)


def test_tensorboard_logger_writes_event_files(tmp_path, smoke_cfg, smoke_dataset):
    pytest.importorskip("tensorboard", reason="the tensorboard extra is not installed")
    cfg, ds = smoke_cfg("tworoom"), smoke_dataset("tworoom")
    out = _train(cfg, ds, tmp_path / "run", logger="tensorboard", **_tiny(cfg))
    events = list((out / "tensorboard").rglob("events.out.tfevents.*"))
    assert events and all(e.stat().st_size > 0 for e in events)
    assert (out / "metrics.csv").exists()  # the harness's own log is always written
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(events[0].parent))
    acc.Reload()
    assert any(t.startswith("train/") for t in acc.Tags()["scalars"]), acc.Tags()


def test_wandb_logger_offline_writes_its_folder(tmp_path, smoke_cfg, smoke_dataset,
                                                monkeypatch):
    pytest.importorskip("wandb", reason="the wandb extra is not installed")
    monkeypatch.delenv("WANDB_MODE", raising=False)  # offline by default
    monkeypatch.setenv("WANDB_SILENT", "true")
    monkeypatch.setenv("WANDB_DIR", str(tmp_path / "wandb-home"))
    cfg, ds = smoke_cfg("tworoom"), smoke_dataset("tworoom")
    out = _train(cfg, ds, tmp_path / "run", logger="wandb", **_tiny(cfg))
    runs = list((out / "wandb").glob("offline-run-*"))
    assert len(runs) == 1, list((out / "wandb").iterdir())
    assert list(runs[0].glob("*.wandb")), list(runs[0].iterdir())
    assert np.isfinite(float(__import__("pandas").read_csv(out / "metrics.csv")
                             ["train/loss"].dropna().iloc[-1]))


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has a GPU")
def test_bench_gpu_without_a_gpu_is_one_line_exit_2(tmp_path):
    res = CliRunner().invoke(app, ["bench", "gpu", "--runs", str(tmp_path)])
    assert res.exit_code == 2, res.output
    assert res.output.strip().splitlines() == [
        "error: no CUDA GPU on this machine: bench gpu measures a GPU (--device cpu --preset "
        "smoke runs the same measurement here at a tiny size)"]


def test_bench_gpu_on_the_cpu_at_the_smoke_size(tmp_path):
    """``harness bench gpu --device cpu --preset smoke``: the same measurement as on a GPU
    (training images/s, peak memory, evaluation episodes/s) at a tiny size."""
    from harness.bench_gpu import bench_gpu
    from harness.config import make_config

    row = bench_gpu(make_config("smoke", "tworoom"), runs=tmp_path, device="cpu", steps=2,
                    data_episodes=4)
    assert row["images_s"] > row["samples_s"] > 0 and row["peak_gib"] > 0
    assert row["eval_episodes"] == 2 and row["episodes_s"] > 0  # smoke: eval.num_envs=2
    assert row["resolution"] == 32 and row["batch"] == 16 and row["encoder"] == "cnn"
    # the row is kept, as a CPU row: the rehearsal's GPU predictions never read it
    saved = tmp_path / "bench" / "cpu-rwm-tworoom-smoke.json"
    assert json.loads(saved.read_text())["samples_s"] == row["samples_s"]
    assert not list((tmp_path / "bench").glob("gpu*.json"))


@pytest.mark.slow  # two spawned trainings: .ci/run runs this file with -m ''
@pytest.mark.parametrize("method", ["lewm", "oracle"])
def test_bench_train_measures_any_method_trained_from_scratch(method, tmp_path, capsys):
    """``harness bench train --method lewm|oracle``: the method's own module and losses,
    through both loops (LeWM's losses are a dict, RWM's and the oracle's a dataclass; the oracle
    reads no frames), with the method named in the table."""
    from harness.bench import bench_train
    from harness.config import make_config

    rows = bench_train(make_config("smoke", "tworoom"), steps=2, runs=tmp_path, method=method)
    assert [r["mode"] for r in rows] == ["plain", "lightning"]
    assert all(r["step_s"] > 0 and r["anon_main_mb"] > 0 for r in rows)
    out = capsys.readouterr().out
    assert f"{method} training throughput (tworoom, smoke" in out
    assert rows[0]["gflop_step"] > 0 and rows[0]["gemm_gflops"] > 0 and "GFLOP per step" in out


def test_a_steps_flops_count_forward_and_backward():
    """The bench's compute floor: a linear layer's step is its forward product and the two of
    its backward pass (input and weight gradients), 3 x 2 x n x in x out FLOPs."""
    from harness.bench import _gemm_gflops, _step_gflop

    class Tiny(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.lin = torch.nn.Linear(8, 4)

        def losses(self, batch):
            return {"total": self.lin(batch["x"]).sum()}

    x = torch.randn(16, 8, requires_grad=True)
    mod = Tiny()
    assert _step_gflop(mod, {"x": x}, "32-true") * 1e9 == 3 * 2 * 16 * 8 * 4
    assert mod.lin.weight.grad is None or not mod.lin.weight.grad.any()  # left as it found it
    assert _gemm_gflops(64, seconds=0.01) > 0


def test_evaluation_runs_on_the_device_the_model_trained_on(tmp_path, monkeypatch):
    """``run_device``: a model trained on a GPU is evaluated (and probed) on this machine's GPU
    when it has one, on the CPU otherwise; a CPU-trained model on the CPU."""
    from envs.files import write_json
    from models.devices import run_device

    write_json(tmp_path / "summary.json", {"device_type": "cuda"})
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert run_device(tmp_path) == torch.device("cpu")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    assert run_device(tmp_path) == torch.device("cuda")
    write_json(tmp_path / "summary.json", {"device_type": "cpu"})
    assert run_device(tmp_path) == torch.device("cpu")
