"""Configs: presets, overrides and their errors, hashing."""

import pytest

from harness.config import (
    PRESETS,
    ConfigError,
    apply_overrides,
    from_dict,
    make_config,
    stable_hash,
    to_dict,
)


@pytest.mark.parametrize("preset", PRESETS)
@pytest.mark.parametrize("env", ["pusht", "tworoom", "cube", "reacher"])
def test_presets_resolve(preset, env):
    cfg = make_config(preset, env)
    assert cfg.env == env and cfg.preset == preset
    assert from_dict(to_dict(cfg)) == cfg


def test_paper_preset_is_table4():
    cfg = make_config("paper", "pusht")
    assert cfg.model.encoder == "vit_tiny" and cfg.data.resolution == 224
    assert cfg.train.lr == 5e-4 and cfg.train.weight_decay == 1e-3
    assert cfg.train.batch_size == 128 and cfg.train.epochs == 10
    assert cfg.train.precision == "bf16-mixed" and cfg.train.grad_clip == 1.0
    assert cfg.model.history == 3 and cfg.model.frame_skip == 5
    assert make_config("paper", "reacher").train.lr == 5e-5
    assert cfg.eval.train_seeds == (0, 42, 3072) and cfg.eval.eval_seeds == (0, 1, 42)


def test_overrides_are_typed():
    cfg = apply_overrides(make_config("smoke", "pusht"),
                          ["train.lr=1e-3", "model.loss_enc=false", "eval.eval_seeds=0,1",
                           "model.encoder=cnn"])
    assert cfg.train.lr == 1e-3 and cfg.model.loss_enc is False
    assert cfg.eval.eval_seeds == (0, 1)


@pytest.mark.parametrize("bad,needle", [
    ("train.nope=1", "valid train keys"),
    ("nope.lr=1", "unknown config section"),
    ("train.lr=abc", "expected float"),
    ("train.lr", "expected section.field=value"),
    ("model.encoder=resnet", "model.encoder"),
    ("model.loss_int=maybe", "expected bool"),
])
def test_bad_overrides(bad, needle):
    with pytest.raises(ConfigError, match=needle):
        apply_overrides(make_config("smoke", "pusht"), [bad])


def test_unknown_preset_and_env():
    with pytest.raises(ConfigError, match="smoke, quick, paper"):
        make_config("huge", "pusht")
    with pytest.raises(ConfigError, match="pusht, tworoom, cube, reacher"):
        make_config("smoke", "atari")


def test_hash_changes_with_config():
    a = make_config("smoke", "pusht")
    b = apply_overrides(a, ["model.lambda_enc=0.5"])
    assert stable_hash(a) != stable_hash(b)
    assert stable_hash(a) == stable_hash(make_config("smoke", "pusht"))
