"""Sweeps and ablations: study validation, the CLI's errors, resumable parallel sweeps on the
journal-file storage, the in-process harness objective, and the closed-loop experiment."""

from __future__ import annotations

import math
import os
import socket
import subprocess
import time

import pytest

from harness.experiments import LOSS_SETS
from sweeps.studies import STUDIES, Range, Study, StudyError, get_study

TINY = ("eval.episodes=2", "train.max_steps=4", "train.val_every=4")
"""Smoke preset, smaller still: a model trains in about a second."""


class CheapObjective:
    """A picklable stand-in for the harness objective (spawned workers import this module)."""

    uses_torch = False

    def __init__(self, study: Study):
        self.study = study

    def __call__(self, trial) -> float:
        p = self.study.suggest(trial)
        trial.report(float(p["plan.h"]), step=0)
        return float(p["plan.h"]) + float(p["rwm.lambda_enc"])


def _grid_study() -> Study:
    return Study("tiny", ("tworoom",), {"plan.h": [5, 10], "rwm.lambda_enc": [0.0, 1.0]})


def _dead_pid() -> int:
    p = subprocess.Popen(["true"])
    p.wait()
    return p.pid


# --- definitions -------------------------------------------------------------------------------
def test_named_studies_are_valid():
    for name in ("seeds", "loss_weights", "h", "loss_sets", "default"):
        st = get_study(name)
        assert st.is_grid and st.default_trials() == st.grid_size > 0
        assert type(st.sampler()).__name__ == "GridSampler"
        assert type(st.pruner()).__name__ == "MedianPruner"
    assert STUDIES["h"].space["plan.h"] == [5, 10, 15, 20, 25]
    assert 0.0 in STUDIES["loss_weights"].space["rwm.lambda_enc"]
    ls = get_study("loss_sets")
    assert ls.overrides({"loss_set": "enc+consist"}) == [
        "rwm.loss_int=false", "rwm.loss_enc=true", "rwm.loss_consist=true"]
    assert set(ls.space["loss_set"]) == set(LOSS_SETS)
    assert get_study("seeds").train_seeds({"seed": 42}, None) == [42]
    tpe = Study("lr", ("pusht",), {"train.lr": Range(1e-4, 1e-3, log=True), "plan.h": [5, 10]})
    assert not tpe.validate().is_grid and type(tpe.sampler()).__name__ == "TPESampler"


@pytest.mark.parametrize("space, match", [
    ({"model.nope": [1]}, "bad search-space key 'model.nope' (unknown key 'model.nope'; "
                          "valid model keys: encoder, "),
    ({"model.lambda_enc": [1.0]}, "unknown key 'model.lambda_enc'"),
    ({"nope": [1]}, "bad search-space key 'nope' (bad key 'nope': expected section.field"),
    ({"foo.bar": [1]}, "unknown config section 'foo'; choose from data, model, rwm"),
    ({"plan.h": []}, "empty choice list for 'plan.h'"),
    ({"plan.h": ["five"]}, "bad choice 'five' for 'plan.h': expected int"),
    ({"plan.h": [5.5]}, "expected int"),
    ({"plan.h": [0]}, "plan.h: input should be greater than or equal to 1"),
    ({"model.encoder": ["cnn", "resnet"]}, "input should be 'cnn', 'vit_tiny' or 'mlp'"),
    ({"rwm.lambda_enc": [True]}, "expected float"),
    ({"rwm.loss_int": (0, 1)}, "give a list of choices, not a range"),
    ({"train.lr": (1e-3, 1e-4)}, "must be < high"),
    ({"train.lr": {1, 2}}, "expected a list of choices or a (low, high) range"),
    ({"eval.eval_seeds": [(0,)]}, "which a sweep cannot vary"),
    ({"loss_set": ["int", "nope"]}, "unknown loss set 'nope'"),
    ({}, "non-empty"),
])
def test_bad_search_space_is_a_clear_error(space, match):
    with pytest.raises(StudyError) as e:
        Study("bad", ("pusht",), space).validate()
    assert isinstance(e.value, ValueError)
    assert match in str(e.value)


def test_unknown_study_is_a_clear_error():
    with pytest.raises(StudyError, match="unknown study 'nope'; choose from seeds, "):
        get_study("nope")
    with pytest.raises(StudyError, match="unknown env"):
        Study("x", ("mars",), {"plan.h": [5]}).validate()


def test_cli_errors_are_one_line_exit_2(tmp_path):
    from typer.testing import CliRunner

    from harness.cli import app

    runner = CliRunner()
    for args, msg in ((["sweep", "--study", "nope"], "unknown study 'nope'"),
                      (["sweep", "--study", "h", "--storage", "redis://x", "--runs",
                        str(tmp_path)], "unsupported storage URL"),
                      (["sweep", "--set", "plan.nope=1", "--runs", str(tmp_path)],
                       "unknown key 'plan.nope'")):
        res = runner.invoke(app, args)
        assert res.exit_code == 2, res.output
        lines = res.output.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: ") and msg in lines[0], lines
    res = runner.invoke(app, ["sweep", "--list"])
    assert res.exit_code == 0 and "loss_sets:" in res.output


# --- storage, workers, resume -------------------------------------------------------------------
@pytest.mark.parametrize("backend", ["journal", "sqlite"])
@pytest.mark.filterwarnings("ignore:Heartbeat of storage")  # the test's own study.ask()
def test_two_workers_then_resume_after_a_kill(tmp_path, backend):
    import optuna
    from optuna.trial import TrialState

    from sweeps.counts import params_key
    from sweeps.run import run_sweep
    from sweeps.storage import journal_path, open_storage

    st = _grid_study()
    obj = CheapObjective(st)
    url = None if backend == "journal" else f"sqlite:///{tmp_path / 'study.db'}"
    kw = dict(preset="smoke", runs=tmp_path, objective=obj, workers=2, storage=url,
              heartbeat=(1, 3), poll_s=0.5)
    res = run_sweep(st, n_trials=2, **kw)
    assert res.workers == 2 and res.exitcodes == [0, 0]
    spec = res.storage
    assert spec == (url or str(journal_path(tmp_path, "tiny-smoke").resolve()))
    assert [t.state for t in res.study.get_trials()] == [TrialState.COMPLETE] * 2

    # a worker killed mid-trial (RUNNING, its pid gone; with an RDB, its heartbeat stopped)
    # and a trial that raised (FAIL), each on a point the workers had taken from the queue
    store = open_storage(spec, heartbeat=kw["heartbeat"])
    study = optuna.load_study(study_name=res.key, storage=store, pruner=st.pruner())
    done = {params_key(t.params) for t in res.study.get_trials()}
    left = [p for p in st.grid_points() if params_key(p) not in done]
    study.enqueue_trial(left[0])
    killed = study.ask()
    st.suggest(killed)
    killed.set_user_attr("worker", {"host": socket.gethostname(), "pid": _dead_pid(),
                                    "start": "0"})
    if url:
        from sweeps.counts import trial_id

        sid = store.get_study_id_from_name(study.study_name)
        store.record_heartbeat(trial_id(store, sid, killed.number))
        time.sleep(kw["heartbeat"][1] + 1.5)  # its last heartbeat is older than the grace
    study.enqueue_trial(left[1])
    failed = study.ask()
    st.suggest(failed)
    study.tell(failed, state=TrialState.FAIL)
    lost = {params_key(killed.params), params_key(failed.params)}

    res = run_sweep(st, n_trials=4, **kw)
    assert res.recovery.stale == [killed.number]
    assert {params_key(p) for p in res.recovery.retried} == lost
    trials = res.study.get_trials()
    complete = [t for t in trials if t.state == TrialState.COMPLETE]
    keys = [params_key(t.params) for t in complete]
    assert len(complete) == 4 and len(set(keys)) == 4  # the full grid, no point twice
    assert set(keys) == {params_key(p) for p in st.grid_points()}
    assert [t.state for t in trials if t.number in (killed.number, failed.number)] == \
        [TrialState.FAIL] * 2

    again = run_sweep(st, n_trials=4, **kw)  # nothing left: no trial is added or redone
    assert again.recovery.todo == 0 and len(again.study.get_trials()) == len(trials)
    assert (res.folder / "trials.csv").exists()


def test_changed_definition_is_refused(tmp_path):
    from sweeps.run import run_sweep

    st = _grid_study()
    run_sweep(st, preset="smoke", runs=tmp_path, objective=CheapObjective(st), n_trials=1)
    other = Study("tiny", ("tworoom",), {"plan.h": [5, 25], "rwm.lambda_enc": [0.0, 1.0]})
    with pytest.raises(StudyError, match="created with another definition"):
        run_sweep(other, preset="smoke", runs=tmp_path, objective=CheapObjective(other))


# --- the harness objective and the experiments (smoke preset) -----------------------------------
def test_objective_in_process_reuses_the_model(tmp_path):
    from optuna.trial import TrialState

    from sweeps.run import run_sweep

    st = Study("hsmoke", ("tworoom",), {"plan.h": [5, 10]})
    res = run_sweep(st, preset="smoke", runs=tmp_path, workers=0, overrides=TINY)
    trials = res.study.get_trials()
    assert [t.state for t in trials] == [TrialState.COMPLETE] * 2
    assert len([d for d in (tmp_path / "models").iterdir() if d.is_dir()]) == 1  # h: no retrain
    cells = [t.user_attrs["cells"][0] for t in trials]
    assert cells[0]["model"] == cells[1]["model"] and cells[0]["eval"] != cells[1]["eval"]
    assert all(0 <= t.value <= 100 and list(t.intermediate_values) == [0] for t in trials)
    assert all(os.path.exists(os.path.join(c["eval"], "episodes.parquet")) for c in cells)


def test_ablation_plans_share_artifacts(tmp_path):
    from harness.experiments import ABLATION_SEED, H_VALUES, plan

    p = plan("table3", preset="smoke", runs=tmp_path)  # default: PushT
    assert p.envs == ["pusht"] and p.seeds == [ABLATION_SEED] == [3072]
    assert plan("table3", preset="smoke", runs=tmp_path, envs=["tworoom"]).envs == ["tworoom"]
    kinds = [j.kind for j in p.jobs]
    methods = {c.method for c in p.cells}  # RWM and the state oracle, each per loss set
    assert methods == {"rwm", "oracle"}
    assert kinds.count("collect") == 1
    assert kinds.count("train") == 5 * len(methods) == kinds.count("eval")
    assert {c.tag for c in p.cells} == set(LOSS_SETS)
    assert not next(c for c in p.cells if c.tag == "enc+consist").cfg.rwm.loss_int
    assert plan("table3", preset="smoke", runs=tmp_path,
                overrides=["eval.train_seeds=0,1"]).seeds == [0, 1]

    p = plan("closeloop", preset="smoke", runs=tmp_path, envs=["tworoom"])
    kinds = [j.kind for j in p.jobs]
    assert kinds.count("collect") == 1 and kinds.count("train") == 1 and kinds.count("eval") == 5
    assert sorted(c.cfg.plan.h for c in p.cells) == list(H_VALUES)
    train = next(j for j in p.jobs if j.kind == "train")
    assert all(train.folder in j.deps for j in p.jobs if j.kind == "eval")


def test_closeloop_smoke_trains_once(tmp_path):
    import pandas as pd

    from envs.files import read_json
    from harness.experiments import plan, run

    p = plan("closeloop", preset="smoke", runs=tmp_path, envs=["tworoom"], overrides=TINY)
    out = run(p, tmp_path, workers=1)
    df = pd.read_parquet(out / "episodes.parquet")
    assert out.parent == tmp_path / "results" and out.name.startswith("closeloop-smoke-")
    assert sorted(df.h.unique()) == [5, 10, 15, 20, 25]
    assert set(df.tag) == {"h5", "h10", "h15", "h20", "h25"}
    assert set(df.train_seed) == {3072} and len(df) == 5 * 2
    models = [d for d in (tmp_path / "models").iterdir() if d.is_dir()]
    assert len(models) == 1 and "-s3072-" in models[0].name
    meta = read_json(out / "meta.json")
    assert meta["failures"] == {} and meta["protocol"]["plan.h"] == [5, 10, 15, 20, 25]
    assert meta["cells"]["tworoom-rwm-s3072-h10"]["config"]["plan"]["h"] == 10


@pytest.mark.parametrize("name, override", [("closeloop", "plan.h=7"),
                                            ("table3", "rwm.loss_int=false"),
                                            ("scaling", "train.max_steps=100")])
def test_an_override_the_tags_set_again_is_refused(tmp_path, name, override):
    """``--set plan.h=7`` on the closed-loop experiment would be overwritten by each tag's h
    while meta.json recorded it: a one-line error instead."""
    from harness.config import ConfigError
    from harness.experiments import plan

    key = override.split("=")[0]
    with pytest.raises(ConfigError, match=f"--set {key}: {name} sets it itself"):
        plan(name, preset="smoke", runs=tmp_path, overrides=[override])
    plan(name, preset="smoke", runs=tmp_path, overrides=["eval.episodes=2"])  # others are fine


def test_cell_sr_is_the_reports_aggregation():
    """A trial's SR of a cell is the report's: the mean over eval seeds of each seed's SR."""
    import pandas as pd

    from reports.aggregate import per_checkpoint
    from sweeps.objective import cell_sr

    ep = pd.DataFrame({"eval_seed": [0, 0, 0, 0, 1, 1], "success": [1, 1, 1, 0, 0, 1],
                       "hard": [True, False, True, False, True, True]})
    sr, hard = cell_sr(ep)
    assert sr == pytest.approx((75.0 + 50.0) / 2) and hard == pytest.approx((100.0 + 50.0) / 2)
    rows = ep.assign(env="pusht", method="rwm", train_seed=0)
    assert sr == pytest.approx(float(per_checkpoint(rows).sr.iloc[0]))
    assert math.isnan(cell_sr(ep.assign(hard=False))[1])
