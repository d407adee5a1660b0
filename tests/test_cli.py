"""The real ``harness`` commands at the smoke preset: collect, train, eval, probe, run, config,
report; exit code 1 for a failed cell, exit code 2 and one line for bad input; the paper
preset's ViT-Tiny through the real training step."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from harness.cli import app

SMOKE = ("--preset", "smoke")


def harness(*args: str):
    return CliRunner().invoke(app, list(args))


def _ok(res) -> str:
    assert res.exit_code == 0, res.output
    assert "Traceback" not in res.output
    return res.output


def test_collect_train_eval(smoke_runs):
    runs = ("--runs", str(smoke_runs))
    out = _ok(harness("collect", "--env", "tworoom", *SMOKE, *runs))
    assert "tworoom: 4 episodes, 240 env steps" in out and "policy tworoom_noisy_expert" in out
    out = _ok(harness("train", "--env", "tworoom", "--method", "rwm", *SMOKE, *runs))
    assert "tworoom rwm seed 0: 12 steps" in out and "val/l_int=" in out and "on cpu" in out
    out = _ok(harness("eval", "--env", "tworoom", "--method", "rwm", *SMOKE, *runs))
    assert "protocol: preset=smoke goal_offset=25 budget=50" in out
    assert "Ours, measured (all goals)" in out and "RWM" in out
    folder = smoke_runs / "results" / out.split("results: ")[1].split("/")[-2]
    meta = json.loads((folder / "meta.json").read_text())
    assert meta["experiment"] == "table1" and meta["methods"] == ["rwm"]


def test_probe_then_report_shows_it(smoke_runs, tmp_path):
    """``harness probe`` writes a results folder that ``harness report`` shows."""
    runs = ("--runs", str(smoke_runs))
    out = _ok(harness("probe", "--env", "tworoom", *SMOKE, *runs))
    assert "Probes: R^2 of frozen-encoder" in out and "probes.parquet" in out
    out = _ok(harness("report", *runs, "--out", str(tmp_path / "report")))
    present = out.split("present: ")[1].splitlines()[0]
    assert "Probes" in present and "Table 1" in present
    html = (tmp_path / "report" / "index.html").read_text()
    assert "No results yet</strong>" not in html.split('id="probes"')[1].split("</section>")[0]


def test_run_with_a_failed_cell_exits_1(smoke_runs):
    """A diverging training fails its cells; the reference cells still run and are shown."""
    res = harness("run", "table1", *SMOKE, "--env", "tworoom", "--method", "rwm", "--workers",
                  "1", "--set", "train.lr=1e30", "--set", "train.grad_clip=0", "--runs",
                  str(smoke_runs))
    assert res.exit_code == 1, res.output
    out = res.output
    assert "failed cell train tworoom rwm s0: TrainingFailed" in out
    assert "failed cell eval tworoom rwm s0: dependency failed" in out
    assert "Reference floors, measured (all goals)" in out and "random actions" in out
    assert "no-op" in out and "results: " in out and "Traceback" not in out


def test_config_shows_every_section_and_its_meaning():
    out = _ok(harness("config", "--env", "cube", "--preset", "paper"))
    for word in ("model.encoder", "'vit_tiny'", "data.policy", "'oracle'", "rwm.lambda_enc",
                 "lewm.sigreg_weight", "gcidm.gcidm_max_horizon", "eval.start_split",
                 "probe.epochs", "Weight of SIGReg"):
        assert word in out, word


@pytest.mark.parametrize("command", ["collect", "train", "eval"])
def test_help_names_every_env_and_method_it_takes(command):
    """--env and --method list the registries, Table 2's env and rows included (the help said
    "pusht, tworoom, cube or reacher" and "rwm, lewm or gcidm" while libero_goal, the oracles
    and bc_libero were accepted)."""
    from envs import BUILTIN_ENVS
    from models.methods import LIBERO_METHODS, METHODS

    out = " ".join(_ok(harness(command, "--help")).replace("│", " ").split())
    for name in (*BUILTIN_ENVS, "libero_goal"):
        assert name in out, name
    if command != "collect":
        for name in (*METHODS, *LIBERO_METHODS, "scripted"):
            assert name in out, name


@pytest.mark.parametrize("args,needle", [
    (["collect", "--env", "mars"], "unknown env 'mars'"),
    (["collect", "--env", "tworoom", "--preset", "huge"], "unknown preset 'huge'"),
    (["train", "--env", "tworoom", "--method", "nope"], "unknown method 'nope'"),
    (["eval", "--env", "tworoom", "--method", "nope"], "unknown method 'nope' for table1"),
    (["run", "table9"], "unknown experiment 'table9'"),
    (["run", "table1", "--method", "nope"], "unknown method 'nope'"),
    (["run", "table1", "--env", "mars"], "unknown env 'mars'"),
    (["train", "--env", "tworoom", "--set", "model.lambda_enc=1"], "unknown key"),
    (["eval", "--env", "tworoom", "--set", "eval.train_seeds="], "eval.train_seeds"),
    (["config", "--set", "model.encoder=resnet"], "input should be 'cnn', 'vit_tiny' or 'mlp'"),
    (["config", "--env", "pusht", "--set", "data.policy=oracle"], "choose from expert, weak"),
])
def test_bad_input_is_one_line_and_exit_2(args, needle, tmp_path):
    res = harness(*args, *(["--runs", str(tmp_path)] if args[0] != "config" else []))
    assert res.exit_code == 2, res.output
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: ") and needle in lines[0], lines
    assert "Traceback" not in res.output


def test_paper_vit_tiny_through_the_training_step(tmp_path):
    """The paper preset's encoder (ViT-Tiny/14, 192-d) at 28 px on a tiny dataset, two steps."""
    tiny = ["data.resolution=28", "data.episodes=2", "data.episode_steps=40", "data.workers=1",
            "data.episodes_per_shard=2", "train.epochs=0", "train.max_steps=2",
            "train.batch_size=4", "train.val_every=2", "train.num_workers=0"]
    out = _ok(harness("train", "--env", "tworoom", "--preset", "paper", "--runs", str(tmp_path),
                      *[a for o in tiny for a in ("--set", o)]))
    assert "tworoom rwm seed 0: 2 steps" in out
    run = next(p for p in (tmp_path / "models").iterdir() if p.is_dir())
    from models.checkpoints import load_module

    module = load_module(run)
    assert module.mcfg.encoder == "vit_tiny" and module.mcfg.latent_dim == 192
    assert type(module.encoder.backbone).__name__ == "ViTEncoder"
    assert len(module.encoder.backbone.blocks.layers) == 12
