"""Results that cannot silently lie: every rows file a later stage or the report trusts is
checked against the checksum written with it; a dataset manifest against its own content hash
and shard list (tests/test_dataset.py); a damaged file is one line naming it, exit 2."""

from __future__ import annotations

import json

import pandas as pd
import pytest
from typer.testing import CliRunner

from harness.cli import app


def _flip(path, at: float = 0.5) -> None:
    data = bytearray(path.read_bytes())
    data[int(len(data) * at)] ^= 0x01
    path.write_bytes(bytes(data))


def _eval(runs):
    return CliRunner().invoke(app, ["eval", "--env", "tworoom", "--preset", "smoke", "--method",
                                    "random", "--runs", str(runs)])


def test_damaged_rows_are_one_line_and_missing_rows_are_rebuilt(tmp_path):
    runs = tmp_path / "runs"
    r = _eval(runs)
    assert r.exit_code == 0, r.output
    (folder,) = [p for p in (runs / "evals").iterdir() if p.is_dir()]
    rows = folder / "episodes.parquet"
    status = json.loads((folder / "status.json").read_text())
    assert len(status["sha256"]) == 64
    first = pd.read_parquet(rows)

    _flip(rows)  # one bit of the cell's rows: the rerun says which file, exit 2
    r = _eval(runs)
    assert r.exit_code == 2 and "Traceback" not in r.output
    line = r.output.strip().splitlines()[-1]
    assert str(rows) in line and "does not match the checksum" in line and "delete" in line

    rows.unlink()  # gone, though the status says done: evaluated again, the same rows
    r = _eval(runs)
    assert r.exit_code == 0, r.output
    again = pd.read_parquet(rows)
    keep = ["eval_seed", "episode", "start_row", "success", "final_distance"]
    assert again[keep].equals(first[keep])

    # the results folder: its rows and strips are checked by the report
    (res,) = [p for p in (runs / "results").iterdir() if p.is_dir()]
    meta = json.loads((res / "meta.json").read_text())
    assert set(meta["checksums"]) >= {"episodes.parquet"}
    assert any(k.startswith("strips/") for k in meta["checksums"])
    _flip(res / "episodes.parquet")
    r = CliRunner().invoke(app, ["report", "--runs", str(runs), "--out", str(tmp_path / "rep")])
    assert r.exit_code == 2 and "does not match the checksum in meta.json" in r.output
    assert "Traceback" not in r.output


@pytest.mark.faults  # several commands end to end: .ci/run runs it
def test_a_cells_images_are_checked_before_the_report_copies_them(tmp_path):
    """An evaluation cell's strip is recorded with its rows; one modified after the cell
    finished is one line when the results are gathered, not a picture the report shows."""
    runs = tmp_path / "runs"
    assert _eval(runs).exit_code == 0
    (folder,) = [p for p in (runs / "evals").iterdir() if p.is_dir()]
    status = json.loads((folder / "status.json").read_text())
    assert "strip.png" in status["images"] and len(status["images"]["strip.png"]) == 64
    _flip(folder / "strip.png", 0.9)
    r = _eval(runs)
    assert r.exit_code == 2 and "Traceback" not in r.output
    line = r.output.strip().splitlines()[-1]
    assert str(folder / "strip.png") in line and "does not match the checksum" in line
    (folder / "strip.png").unlink()  # recorded, then gone: one line as well
    r = _eval(runs)
    assert r.exit_code == 2 and "strip.png" in r.output.strip().splitlines()[-1]
    # the config the cell ran with is recorded too
    assert "config.json" in status["images"]
    (folder / "config.json").write_text("{not json")
    r = _eval(runs)
    assert r.exit_code == 2 and str(folder / "config.json") in r.output.strip().splitlines()[-1]


def test_a_damaged_part_is_evaluated_again(tmp_path):
    """An interrupted evaluation's part that no longer matches its checksum is not reused."""
    runs = tmp_path / "runs"
    assert _eval(runs).exit_code == 0
    (folder,) = [p for p in (runs / "evals").iterdir() if p.is_dir()]
    from harness.rows import write_part

    first = pd.read_parquet(folder / "episodes.parquet")
    assert not list(folder.glob("seed*.parquet*"))  # a finished cell keeps its rows only
    (es,) = set(first["eval_seed"])
    part = folder / f"seed{es}.parquet"  # the evaluation as an interrupted run left it
    write_part(first[first["eval_seed"] == es], part)
    assert (folder / f"{part.name}.sha256").exists()
    (folder / "episodes.parquet").unlink()
    (folder / "status.json").write_text(json.dumps({"state": "running"}))
    _flip(part)
    r = _eval(runs)
    assert r.exit_code == 0, r.output
    again = pd.read_parquet(folder / "episodes.parquet")
    assert again["success"].equals(first["success"])
    assert again["final_distance"].equals(first["final_distance"])


def test_a_training_is_the_same_through_harness_train_and_harness_run(tmp_path):
    """The weights of a model folder are a function of its key: the in-process command and the
    stage processes of ``harness run`` train with the same thread count (``train.threads``)."""
    import torch

    from harness.config import apply_overrides, make_config
    from harness.runs import model_dir, model_key

    a, b = tmp_path / "a", tmp_path / "b"
    r = CliRunner().invoke(app, ["train", "--env", "tworoom", "--method", "rwm", "--preset",
                                 "smoke", "--runs", str(a)])
    assert r.exit_code == 0, r.output
    r = CliRunner().invoke(app, ["run", "table1", "--preset", "smoke", "--env", "tworoom",
                                 "--method", "rwm", "--workers", "1", "--runs", str(b)])
    assert r.exit_code == 0, r.output
    cfg = make_config("smoke", "tworoom")
    (ma,), (mb,) = (list((x / "models").glob("tworoom-rwm-s0-*")) for x in (a, b))
    assert ma.name == mb.name == model_dir(cfg, "rwm", 0, a).name
    sa = torch.load(ma / "model.ckpt", weights_only=False)["state_dict"]
    sb = torch.load(mb / "model.ckpt", weights_only=False)["state_dict"]
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    two = apply_overrides(cfg, ["train.threads=2"])
    assert model_key(two, "rwm", 0)["train"]["threads"] == 2
    assert "threads" not in model_key(apply_overrides(cfg, ["train.threads=0"]), "rwm",
                                      0)["train"]


def test_options_and_overrides_that_would_be_ignored_are_refused(tmp_path):
    runs = str(tmp_path / "runs")
    for args, why in ((["run", "table1", "--timeout-min", "0"], "--timeout-min applies to "
                       "--launcher slurm or submitit-local"),
                      (["run", "table1", "--max-jobs", "3"], "--max-jobs applies to --launcher "
                       "slurm"),
                      (["sweep", "--study", "h", "--preset", "smoke", "--set", "plan.h=7"],
                       "--set plan.h: the study h sweeps it itself"),
                      (["sweep", "--study", "seeds", "--preset", "smoke", "--set",
                        "eval.train_seeds=0"], "--set eval.train_seeds: the study seeds"),
                      (["train", "--env", "tworoom", "--preset", "smoke", "--set",
                        "train.threads=4096"], "train.threads=4096 exceeds")):
        r = CliRunner().invoke(app, [*args, "--runs", runs])
        assert r.exit_code == 2 and why in r.output, (args, r.output)
        assert "Traceback" not in r.output
    assert not (tmp_path / "runs" / "datasets").exists()  # refused before any work


def test_a_foreign_or_reshaped_checkpoint_and_a_bad_lock_path_are_one_line(tmp_path):
    import shutil

    import torch

    runs = tmp_path / "runs"
    for method in ("rwm", "oracle"):
        r = CliRunner().invoke(app, ["train", "--env", "tworoom", "--method", method,
                                     "--preset", "smoke", "--runs", str(runs)])
        assert r.exit_code == 0, r.output
    (rwm,) = (runs / "models").glob("tworoom-rwm-s0-*")
    (oracle,) = (runs / "models").glob("tworoom-oracle-s0-*")
    good = tmp_path / "good.ckpt"
    shutil.copyfile(rwm / "model.ckpt", good)

    def ev():
        return CliRunner().invoke(app, ["eval", "--env", "tworoom", "--method", "rwm",
                                        "--preset", "smoke", "--runs", str(runs)])

    shutil.copyfile(oracle / "model.ckpt", rwm / "model.ckpt")  # another method's weights
    r = ev()
    assert r.exit_code == 2 and "not a rwm checkpoint" in r.output and str(rwm) in r.output
    ck = torch.load(good, weights_only=False)
    name = next(k for k in ck["state_dict"] if k.endswith("weight"))
    ck["state_dict"][name] = ck["state_dict"][name][:1]  # a reshaped weight
    torch.save(ck, rwm / "model.ckpt")
    r = ev()
    assert r.exit_code == 2 and "size mismatch" in r.output and "Traceback" not in r.output
    shutil.copyfile(good, rwm / "model.ckpt")
    r = ev()  # the evaluation's folder, then its lock path made a folder
    assert r.exit_code == 0, r.output
    (folder,) = [p for p in (runs / "evals").iterdir()
                 if p.is_dir() and not p.name.startswith(".")]
    shutil.rmtree(folder)
    path = folder.with_name(f".{folder.name}.lock")
    path.unlink(missing_ok=True)
    path.mkdir()
    r = ev()
    assert r.exit_code == 2 and "cannot be opened" in r.output and str(path) in r.output


@pytest.mark.faults  # several commands end to end: .ci/run runs it
def test_results_paths_of_the_wrong_kind_and_a_damaged_shard_are_one_line(tmp_path):
    """A results folder that is a file stops `harness eval` before any job, and `harness
    report`; so does a `results` path that is a file; `harness collect` of a dataset that
    exists checks its shards."""
    import shutil

    runs = tmp_path / "runs"
    assert _eval(runs).exit_code == 0
    (res,) = [p for p in (runs / "results").iterdir() if p.is_dir()]
    shutil.rmtree(res)
    res.write_text("x")
    for args in (None, ["report", "--runs", str(runs), "--out", str(tmp_path / "o")]):
        r = _eval(runs) if args is None else CliRunner().invoke(app, args)
        assert r.exit_code == 2 and "Traceback" not in r.output, r.output
        line = r.output.strip().splitlines()[-1]
        assert str(res) in line and "is a file where a results folder belongs" in line
    res.unlink()
    shutil.move(runs / "results", tmp_path / "kept")
    (runs / "results").write_text("x")
    r = CliRunner().invoke(app, ["report", "--runs", str(runs), "--out", str(tmp_path / "o")])
    assert r.exit_code == 2 and "is not a folder" in r.output.strip().splitlines()[-1]

    (data,) = [p for p in (runs / "datasets").iterdir() if p.is_dir()]
    shard = sorted(data.glob("shard-*.arrow"))[0]
    _flip(shard)
    r = CliRunner().invoke(app, ["collect", "--env", "tworoom", "--preset", "smoke", "--runs",
                                 str(runs)])
    assert r.exit_code == 2 and "Traceback" not in r.output
    assert str(shard) in r.output and "checksum mismatch" in r.output


@pytest.mark.parametrize("meta, says", [
    ("[1, 2, 3]", "meta.json holds list, not an object"),
    ("42", "meta.json holds int, not an object"),
    (None, "names an unknown experiment 'table9'"),
])
def test_a_meta_json_of_another_shape_or_experiment_is_one_line(tmp_path, meta, says):
    import shutil

    from test_reports import RUNS

    runs = tmp_path / "runs"
    shutil.copytree(RUNS, runs)
    folder = sorted(p for p in (runs / "results").iterdir() if p.is_dir())[0]
    path = folder / "meta.json"
    if meta is None:
        m = json.loads(path.read_text())
        m["experiment"] = "table9"
        meta = json.dumps(m)
    path.write_text(meta)
    r = CliRunner().invoke(app, ["report", "--runs", str(runs), "--out", str(tmp_path / "o")])
    assert r.exit_code == 2 and "Traceback" not in r.output, r.output
    line = r.output.strip().splitlines()[-1]
    assert str(folder) in line and says in line


def test_a_model_config_edited_after_training_is_one_line(smoke_model, tmp_path):
    """config.json says what trained a model; edited afterwards (another latent size, another
    learning rate) it no longer matches the checkpoint's own sections: one line naming it."""
    import shutil

    from models.checkpoints import CheckpointError, load_module

    run = tmp_path / "run"
    shutil.copytree(smoke_model("tworoom", "rwm"), run)
    load_module(run)  # as trained: loads
    info = json.loads((run / "config.json").read_text())
    info["train"]["lr"] = info["train"]["lr"] * 10
    (run / "config.json").write_text(json.dumps(info))
    with pytest.raises(CheckpointError, match=r"config.json: its 'train' section does not "
                                              r"match the checkpoint's"):
        load_module(run)
