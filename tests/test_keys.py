"""Which config fields change which artifact folder, per method: a key holds exactly the fields
its stage reads, so a LeWM setting never retrains RWM and plan.h never retrains anything.

Every field of every section is changed in turn (to another valid value) and the folders that
change are compared with the sets written out below.
"""

from __future__ import annotations

import typing
from pathlib import Path

import pytest

from harness.config import SECTIONS, Config, apply_overrides, make_config
from harness.runs import dataset_dir, eval_dir, model_dir, probe_dir

RUNS = Path("/runs")
BASE_OVERRIDES = ["data.resolution=28", "train.heldout_frac=0.1"]
"""28 px allows model.encoder=vit_tiny; a held-out fraction allows eval.start_split=heldout."""

DATA = {"data.episodes", "data.episode_steps", "data.resolution", "data.seed",
        "data.episodes_per_shard", "data.render_every", "data.render"}  # not data.workers; TwoRoom's policy
# reads no parameter; data.supersample (MuJoCo envs only) is tested on Reacher below
SHARED = {"model.encoder", "model.latent_dim", "model.cnn_width", "model.latent_norm",
          "model.frame_skip", "model.history"}  # not mlp_hidden, mlp_layers: the mlp encoder's
# (tested with it below)
TRAIN = {"train.max_steps", "train.epochs", "train.batch_size", "train.lr", "train.weight_decay",
         "train.warmup_frac", "train.grad_clip", "train.precision", "train.val_frac",
         "train.heldout_frac", "train.devices", "train.threads"}  # not val_every,
# num_workers, accelerator, strategy, logger (devices: the effective batch; threads: the CPU's
# reduction order; each left out when 1, so the one-device, one-thread keys stay as they were)
RWM = {"rwm.idm_hidden", "rwm.segment", "rwm.segment_min", "rwm.loss_int", "rwm.loss_enc", "rwm.loss_consist",
       "rwm.lambda_enc", "rwm.lambda_consist", "rwm.consist_stopgrad"}
LEWM = {"lewm.segment", "lewm.pred_layers", "lewm.pred_heads", "lewm.pred_dim_head",
        "lewm.pred_mlp", "lewm.pred_dropout", "lewm.proj_hidden", "lewm.sigreg_weight",
        "lewm.sigreg_dirs"}
GCIDM = {"gcidm.gcidm_hidden", "gcidm.gcidm_max_horizon"}
EVAL = {"eval.goal_offset", "eval.budget", "eval.episodes", "eval.eval_seeds",
        "eval.start_split"}  # not train_seeds, num_envs, strips
CEM = {"plan.cem_samples", "plan.cem_iters", "plan.cem_topk", "plan.cem_horizon",
       "plan.cem_receding"}
PROBE = {"probe.epochs", "probe.hidden", "probe.lr", "probe.batch_size", "probe.val_frac"}

MODEL_KEY = {
    "rwm": DATA | SHARED | RWM | TRAIN,
    "lewm": DATA | (SHARED - {"model.latent_norm"}) | LEWM | TRAIN,
    "gcidm": DATA | (SHARED - {"model.latent_norm"}) | LEWM | GCIDM | TRAIN,
    "oracle": DATA | {"model.frame_skip", "model.history"} | RWM | TRAIN,  # no image encoder
    "oracle_gc": DATA | {"model.frame_skip", "model.history"} | GCIDM | TRAIN,
}
EVAL_KEY = {
    "rwm": MODEL_KEY["rwm"] | {"plan.h", "plan.horizon"} | EVAL,
    "lewm": MODEL_KEY["lewm"] | CEM | EVAL,
    "gcidm": MODEL_KEY["gcidm"] | EVAL,
    "oracle": MODEL_KEY["oracle"] | {"plan.h", "plan.horizon"} | EVAL,
    "oracle_gc": MODEL_KEY["oracle_gc"] | EVAL,
    "random": DATA | {"model.frame_skip"} | EVAL,
    "noop": DATA | {"model.frame_skip"} | EVAL,
}


SPECIAL = {"data.render_every": 5, "data.supersample": None}
"""Fields whose +1 is not valid here: render_every must divide frame_skip (5); supersample
applies to MuJoCo envs only (TwoRoom is the base)."""


def _alternative(value, annotation, key: str = ""):
    """Another valid value of a field (None: the field has no alternative to try)."""
    if key in SPECIAL:
        return SPECIAL[key]
    if typing.get_origin(annotation) is typing.Literal:
        others = [a for a in typing.get_args(annotation) if a != value]
        return others[0] if others else None
    if isinstance(value, bool):
        return not value
    if isinstance(value, int):
        return value + 1
    if isinstance(value, float):
        return value * 2 if value else 0.5
    if isinstance(value, tuple):
        return value + (value[-1] + 1,)
    return None  # data.policy: TwoRoom has a single policy


def _fmt(v) -> str:
    if isinstance(v, bool):
        return str(v).lower()
    if isinstance(v, tuple):
        return ",".join(map(str, v))
    return str(v)


def _changed_by(folder, base: Config) -> set[str]:
    """The fields whose change alone changes ``folder(cfg)``."""
    ref = folder(base)
    out = set()
    for section in SECTIONS:
        sub = getattr(base, section)
        for name, f in type(sub).model_fields.items():
            new = _alternative(getattr(sub, name), f.annotation, f"{section}.{name}")
            if new is None:
                continue
            cfg = apply_overrides(base, [f"{section}.{name}={_fmt(new)}"])
            if folder(cfg) != ref:
                out.add(f"{section}.{name}")
    return out


@pytest.fixture(scope="module")
def base():
    return apply_overrides(make_config("smoke", "tworoom"), BASE_OVERRIDES)


def test_dataset_key(base):
    assert _changed_by(lambda c: dataset_dir(c, RUNS), base) == DATA
    pusht = apply_overrides(make_config("smoke", "pusht"), BASE_OVERRIDES)
    assert "data.policy_scale" not in _changed_by(lambda c: dataset_dir(c, RUNS), pusht)  # expert
    weak = apply_overrides(pusht, ["data.policy=weak"])  # the weak policy reads policy_scale
    assert "data.policy_scale" in _changed_by(lambda c: dataset_dir(c, RUNS), weak)
    reacher = make_config("smoke", "reacher")
    assert dataset_dir(apply_overrides(reacher, ["data.supersample=4"]), RUNS) != \
        dataset_dir(reacher, RUNS)


@pytest.mark.parametrize("method", sorted(MODEL_KEY))
def test_model_key(method, base):
    assert _changed_by(lambda c: model_dir(c, method, 0, RUNS), base) == MODEL_KEY[method]
    assert model_dir(base, method, 0, RUNS) != model_dir(base, method, 42, RUNS)


@pytest.mark.parametrize("method", sorted(EVAL_KEY))
def test_eval_key(method, base):
    assert _changed_by(lambda c: eval_dir(c, method, 0, RUNS), base) == EVAL_KEY[method]


def test_heldout_evaluations_depend_on_the_held_out_fraction(base):
    held = apply_overrides(base, ["eval.start_split=heldout"])
    other = apply_overrides(held, ["train.heldout_frac=0.3"])
    assert eval_dir(held, "random", 0, RUNS) != eval_dir(other, "random", 0, RUNS)


@pytest.mark.parametrize("method", ["rwm", "lewm"])
def test_probe_key(method, base):
    assert _changed_by(lambda c: probe_dir(c, method, 0, RUNS), base) == \
        MODEL_KEY[method] | PROBE


def test_one_device_keys_are_those_of_before(base):
    """The GPU and logger fields keep the keys of one-device runs as they were: the model key
    holds ``devices`` only when it is not 1, and never the accelerator, strategy or logger."""
    from harness.runs import model_key

    key = model_key(base, "rwm", 0)["train"]
    assert not {"accelerator", "devices", "strategy", "logger"} & set(key)
    for o in ("train.accelerator=cpu", "train.strategy=ddp", "train.logger=tensorboard"):
        assert model_dir(apply_overrides(base, [o]), "rwm", 0, RUNS) == model_dir(base, "rwm", 0,
                                                                                  RUNS)
    two = apply_overrides(base, ["train.devices=2"])
    assert model_key(two, "rwm", 0)["train"]["devices"] == 2


def test_encoder_fields_enter_only_the_keys_of_their_encoder(base):
    """cnn_width is the CNN's, mlp_hidden/mlp_layers the state encoder's: each enters a model
    key only with its encoder, so the CNN runs keep the keys they had before the state track."""
    state = apply_overrides(base, ["model.encoder=mlp", "data.render=false"])
    changed = _changed_by(lambda c: model_dir(c, "rwm", 0, RUNS), state)
    assert {"model.mlp_hidden", "model.mlp_layers"} <= changed
    assert "model.cnn_width" not in changed
    # the oracles read no encoder field, with either encoder
    assert model_dir(state, "oracle", 0, RUNS) == model_dir(
        apply_overrides(state, ["model.encoder=cnn", "model.mlp_hidden=7"]), "oracle", 0, RUNS)


def test_rendered_datasets_keep_their_keys(base):
    """data.render=true (the default) is left out of the dataset key: the datasets collected
    before the option keep their folders; false is a different dataset."""
    from harness.runs import data_key

    assert "render" not in data_key(base)["data"]
    assert data_key(apply_overrides(base, ["data.render=false"]))["data"]["render"] is False
