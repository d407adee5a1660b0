"""Configs: presets, overrides, one validation for the CLI, files and checkpoints, hashing."""

import json

import pytest

from harness.config import (
    PRESETS,
    SECTIONS,
    ConfigError,
    apply_overrides,
    describe,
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
    assert from_dict(json.loads(json.dumps(to_dict(cfg)))) == cfg


def test_paper_preset_is_table4():
    cfg = make_config("paper", "pusht")
    assert cfg.model.encoder == "vit_tiny" and cfg.data.resolution == 224
    assert cfg.train.lr == 5e-4 and cfg.train.weight_decay == 1e-3
    assert cfg.train.batch_size == 128 and cfg.train.epochs == 10
    assert cfg.train.precision == "bf16-mixed" and cfg.train.grad_clip == 1.0
    # the CPU presets train in fp32 (bf16 autocast is emulated on a CPU without AVX512-BF16)
    for env in ("pusht", "tworoom", "cube", "reacher"):
        assert make_config("quick", env).train.precision == "32-true"
    assert cfg.model.history == 3 and cfg.model.frame_skip == 5
    assert make_config("paper", "reacher").train.lr == 5e-5
    assert cfg.eval.train_seeds == (0, 42, 3072) and cfg.eval.eval_seeds == (0, 1, 42)


def test_overrides_are_typed():
    cfg = apply_overrides(make_config("smoke", "pusht"),
                          ["train.lr=1e-3", "rwm.loss_enc=false", "eval.eval_seeds=0,1",
                           "model.encoder=cnn", "lewm.sigreg_weight=0.2"])
    assert cfg.train.lr == 1e-3 and cfg.rwm.loss_enc is False
    assert cfg.eval.eval_seeds == (0, 1) and cfg.lewm.sigreg_weight == 0.2


def test_override_order_does_not_matter():
    base = make_config("smoke", "tworoom")
    a = apply_overrides(base, ["eval.start_split=heldout", "train.heldout_frac=0.25"])
    b = apply_overrides(base, ["train.heldout_frac=0.25", "eval.start_split=heldout"])
    assert a == b and a.eval.start_split == "heldout"


@pytest.mark.parametrize("bad,needle", [
    ("train.nope=1", "unknown key 'train.nope'; valid train keys: max_steps, "),
    ("nope.lr=1", "unknown config section 'nope'; choose from data, model, rwm"),
    ("train.lr=abc", "bad value 'abc' for train.lr: expected float"),
    ("train.lr", "expected section.field=value"),
    ("model.encoder=resnet", "model.encoder: input should be 'cnn', 'vit_tiny' or 'mlp'"),
    ("rwm.loss_int=maybe", "for rwm.loss_int: expected bool"),
    ("eval.train_seeds=", "eval.train_seeds: tuple should have at least 1 item"),
    ("eval.eval_seeds=0,-1", "greater than or equal to 0"),
    ("plan.h=0", "plan.h: input should be greater than or equal to 1"),
    ("train.val_frac=1", "train.val_frac: input should be less than 1"),
    ("model.lambda_enc=0.5", "unknown key 'model.lambda_enc'; valid model keys"),
    ("eval.start_split=heldout", "needs train.heldout_frac > 0"),
    ("model.encoder=vit_tiny", "needs data.resolution a multiple of 14"),
    ("data.policy=random", "unknown data.policy 'random' for pusht; choose from expert, weak"),
])
def test_bad_overrides_are_one_line(bad, needle):
    with pytest.raises(ConfigError) as e:
        apply_overrides(make_config("smoke", "pusht"), [bad])
    assert needle in str(e.value) and "\n" not in str(e.value), str(e.value)


def test_losses_all_off_is_refused():
    with pytest.raises(ConfigError, match="at least one RWM loss term must be on"):
        apply_overrides(make_config("smoke", "pusht"),
                        ["rwm.loss_int=false", "rwm.loss_enc=false", "rwm.loss_consist=false"])


@pytest.mark.parametrize("path,value,needle", [
    (("model", "encoder"), "resnet", "bad value 'resnet' for model.encoder"),
    (("eval", "train_seeds"), [], "eval.train_seeds: tuple should have at least 1 item"),
    (("train", "nope"), 1, "unknown key 'train.nope'"),
    (("data", "episodes"), 0, "bad value 0 for data.episodes"),
])
def test_a_file_is_validated_as_strictly_as_the_cli(path, value, needle):
    d = to_dict(make_config("smoke", "tworoom"))
    d[path[0]][path[1]] = value
    with pytest.raises(ConfigError, match=needle.replace("(", r"\(")):
        from_dict(d)


def test_a_checkpoint_config_is_validated_by_the_models_schema():
    from envs.config import parse
    from models.config import ModelConfig

    with pytest.raises(ConfigError, match="bad value 'resnet' for model.encoder"):
        parse(ModelConfig, {"encoder": "resnet"}, "model")
    with pytest.raises(ConfigError, match="unknown key 'model.sigreg_weight'"):
        parse(ModelConfig, {"sigreg_weight": 0.09}, "model")


def test_configs_are_frozen():
    cfg = make_config("smoke", "pusht")
    with pytest.raises(Exception, match="frozen"):
        cfg.train.lr = 1.0


def test_every_field_is_documented():
    for section in SECTIONS:
        for name, doc in describe(section):
            assert doc, f"{section}.{name} has no docstring"


def test_unknown_preset_and_env():
    with pytest.raises(ConfigError, match="smoke, quick, paper"):
        make_config("huge", "pusht")
    with pytest.raises(ConfigError, match="pusht, tworoom, cube, reacher"):
        make_config("smoke", "atari")


def test_hash_changes_with_config():
    a = make_config("smoke", "pusht")
    b = apply_overrides(a, ["rwm.lambda_enc=0.5"])
    assert stable_hash(a) != stable_hash(b)
    assert stable_hash(a) == stable_hash(make_config("smoke", "pusht"))


@pytest.mark.parametrize("override, message", [
    ("eval.eval_seeds=0,1,0", "eval.eval_seeds repeats 0"),
    ("eval.train_seeds=42,42", "eval.train_seeds repeats 42"),
    ("eval.train_seeds=4294967296", "less than 4294967296"),
    ("eval.eval_seeds=-1", "greater than or equal to 0"),
    ("data.seed=4294967296", "less than 4294967296"),
])
def test_seeds_that_would_count_twice_or_fail_later_are_refused(override, message):
    """A repeated eval seed would count its episodes twice; a seed of 2^32 or more fails in
    numpy only after the collection: both are refused before anything runs."""
    from harness.config import ConfigError, apply_overrides, make_config

    with pytest.raises(ConfigError, match=message):
        apply_overrides(make_config("smoke", "pusht"), [override])
    assert apply_overrides(make_config("smoke", "pusht"), ["eval.eval_seeds=0,1"]).eval.eval_seeds \
        == (0, 1)
