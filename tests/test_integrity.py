"""Results that cannot silently lie: every rows file a later stage or the report trusts is
checked against the checksum written with it; a dataset manifest against its own content hash
and shard list (tests/test_dataset.py); a damaged file is one line naming it, exit 2."""

from __future__ import annotations

import json

import pandas as pd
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


def test_a_damaged_part_is_evaluated_again(tmp_path):
    """An interrupted evaluation's part that no longer matches its checksum is not reused."""
    runs = tmp_path / "runs"
    assert _eval(runs).exit_code == 0
    (folder,) = [p for p in (runs / "evals").iterdir() if p.is_dir()]
    first = pd.read_parquet(folder / "episodes.parquet")
    (part,) = folder.glob("seed*.parquet")
    assert (folder / f"{part.name}.sha256").exists()
    (folder / "episodes.parquet").unlink()  # the evaluation as an interrupted run left it
    (folder / "status.json").write_text(json.dumps({"state": "running"}))
    _flip(part)
    r = _eval(runs)
    assert r.exit_code == 0, r.output
    again = pd.read_parquet(folder / "episodes.parquet")
    assert again["success"].equals(first["success"])
    assert again["final_distance"].equals(first["final_distance"])
