"""Report builders: golden tables from the fixture runs folder, figures, the HTML report, CLI.

The fixture (``tests/fixtures/results/``, made by ``tests/fixtures/make_fixture.py``) is a small
hand-made runs folder; the golden files pin the rendered tables. After a deliberate change to a
table, regenerate them with ``.venv/bin/python tests/fixtures/make_fixture.py --golden`` and
review the diff.
"""

from __future__ import annotations

import importlib.util
import json
import re
from pathlib import Path

import pandas as pd
import pytest
from conftest import run_python, seal_results

FIXTURES = Path(__file__).parent / "fixtures"
RUNS = FIXTURES / "results"
GOLDEN = FIXTURES / "golden"
PNG = b"\x89PNG\r\n\x1a\n"


def _make_fixture():
    spec = importlib.util.spec_from_file_location("make_fixture", FIXTURES / "make_fixture.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _read(name: str) -> pd.DataFrame:
    fname = "probes.parquet" if name.startswith("probes") else "episodes.parquet"
    return pd.read_parquet(RUNS / "results" / name / fname)


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """The fixture report, built once in a fresh interpreter that must not import torch."""
    out = tmp_path_factory.mktemp("report")
    code = ("import json, sys; from pathlib import Path; from reports.html import build; "
            f"r = build(Path({str(RUNS)!r}), Path({str(out)!r})); "
            "print(json.dumps({'index': str(r.index), 'present': r.present, "
            "'missing': r.missing, 'errors': r.errors, "
            "'heavy': sorted(m for m in ('torch', 'models', 'lightning', 'probes', 'envs', "
            "'harness', 'sweeps') "
            "if m in sys.modules)}))")
    return out, json.loads(run_python(code).strip().splitlines()[-1])


# --- tables ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", sorted(p.name for p in GOLDEN.glob("*.*")))
def test_tables_match_golden(name):
    texts = _make_fixture().golden_texts()
    assert name in texts, f"golden file {name} has no builder"
    assert texts[name] == (GOLDEN / name).read_text(), (
        f"{name} differs from its golden file; if intended, run "
        "`.venv/bin/python tests/fixtures/make_fixture.py --golden` and review the diff")


def test_every_table_has_golden_files():
    texts = _make_fixture().golden_texts()
    assert set(texts) == {p.name for p in GOLDEN.glob("*.*")}
    assert {n.split(".")[0] for n in texts} >= {"table1", "table3", "closeloop", "probes"}


def test_table1_published_block_is_separate_and_ours_match_aggregate():
    from reports import tables
    from reports.aggregate import sr_table

    df = _read("table1-smoke")
    spec = tables.table1_spec(df)
    kinds = [b.kind for b in spec.blocks]
    assert kinds[-1] == "published" and kinds.count("published") == 1
    assert "not our measurements" in spec.blocks[-1].title
    ours = [c for b in spec.blocks if b.kind != "published" for r in b.rows for c in r]
    assert "95.44 ± 0.69" not in ours
    pub_rows = {(r[0], r[1]): r for r in spec.blocks[-1].rows}
    assert pub_rows[("RWM", "Representation plan + IDM")][2:7] == [
        "95.44 ± 0.69", "100.00 ± 0.00", "97.89 ± 0.19", "99.67 ± 0.00", "98.25 ± 0.14"]
    assert pub_rows[("LeWM", "CEM 300×(30/10)")][6] == "85.75"
    # our RWM PushT cell is the aggregate's number
    long = sr_table(df)
    r = long[(long.method == "rwm") & (long.env == "pusht")].iloc[0]
    rwm = next(row for row in spec.blocks[0].rows if row[0] == "RWM")
    assert rwm[2] == f"{r['mean']:.1f} ± {r['std']:.1f}"
    # floors in their own block, hard goals in their own blocks
    titles = [b.title for b in spec.blocks]
    assert any("Reference floors" in t for t in titles)
    assert any("hard goals" in t for t in titles)


def test_published_numbers():
    from reports import published as pub

    rows = {(r.method, r.inference): r for r in pub.TABLE1}
    assert str(rows[("INTACT", "Goal-conditioned IDM")].macro) == "95.33 ± 0.58"
    assert str(rows[("GC-IDM", "Goal-conditioned IDM")].values["pusht"]) == "84.7 ± 5.0"
    assert str(rows[("PRISM†", "MPPI 128×30")].values["pusht"]) == "89 ± 4"
    assert rows[("PRISM†", "MPPI 128×30")].values["reacher"] is None
    assert {k: v.mean for k, v in pub.TABLE3.items()} == {
        "int": 95.56, "enc+consist": 39.37, "int+enc": 96.17, "int+consist": 95.23, "all": 96.0}
    assert {h: v.mean for h, v in pub.CLOSELOOP_MACRO.items()} == {5: 98.33, 25: 69.17}
    assert all(r.published and r.source.startswith("RWM paper") for r in pub.TABLE1)


def test_tables_from_empty_frames_do_not_crash():
    from reports import tables
    from reports.render import FORMATS

    empty = pd.DataFrame()
    for fn in (tables.table1, tables.table3, tables.closeloop_table):
        for f in FORMATS:
            assert fn(empty, fmt=f)
    assert "98.33" in tables.closeloop_table(empty)


def test_tables_without_hard_goals():
    from reports import tables

    df = _read("table1-smoke").assign(hard=False)
    spec = tables.table1_spec(df)
    assert not any("hard goals" in b.title for b in spec.blocks)
    t3 = tables.table3_spec(_read("table3-smoke").assign(hard=False))
    assert {r[5] for r in t3.blocks[0].rows} == {"-"}


def test_latex_is_booktabs_and_escaped():
    from reports import tables

    tex = tables.table1(_read("table1-smoke"), fmt="tex")
    assert "\\toprule" in tex and "\\midrule" in tex and "\\bottomrule" in tex
    assert "±" not in tex and "$\\pm$" in tex and "rwm\\_paper" in tex


# --- figures ---------------------------------------------------------------------------------------
def test_every_figure_is_written(tmp_path):
    from reports import figures

    t1, t3, cl, pr = (_read(n) for n in ("table1-smoke", "table3-smoke", "closeloop-smoke",
                                         "probes-smoke"))
    paths = [figures.table1_figure(t1, tmp_path), figures.table3_figure(t3, tmp_path),
             figures.closeloop_figure(cl, tmp_path), figures.probe_r2_figure(pr, tmp_path),
             figures.constructed_probe_figure(pr, tmp_path)]
    for p in paths:
        assert p is not None and p.read_bytes()[:8] == PNG
    assert len({p.name for p in paths}) == len(paths)
    for fn in (figures.table1_figure, figures.table3_figure, figures.closeloop_figure,
               figures.probe_r2_figure, figures.constructed_probe_figure):
        assert fn(None, tmp_path) is None
        assert fn(pd.DataFrame(), tmp_path) is None


def test_strips_are_found_through_meta_json(tmp_path):
    from reports import figures, results

    rs = results.read(RUNS / "results" / "table1-smoke")
    strips = figures.episode_strips(rs, tmp_path)
    assert [(s["env"], s["method"]) for s in strips] == [
        ("pusht", "rwm"), ("pusht", "random"), ("tworoom", "rwm")]
    assert all(s["path"].read_bytes()[:8] == PNG for s in strips)
    dec = figures.decode_strips(results.read(RUNS / "results" / "probes-smoke"), tmp_path / "d")
    assert [(e, m) for e, m, _ in dec] == [("pusht", "rwm"), ("tworoom", "rwm")]
    assert rs.strip_of("cube-rwm-s0") is None and rs.strip_of("no-such-cell") is None


def test_results_are_read_from_meta_json_not_folder_names(tmp_path):
    import shutil

    from reports import results

    shutil.copytree(RUNS / "results" / "table3-smoke", tmp_path / "results" / "my ablation")
    (found,) = results.find(tmp_path)
    assert (found.experiment, found.preset, found.usable) == ("table3", "smoke", True)
    meta = json.loads((found.path / "meta.json").read_text())
    meta["schema_version"] = 99
    (found.path / "meta.json").write_text(json.dumps(meta))
    assert "schema version 99" in results.read(found.path).error


def test_the_ledger_reads_a_method_run_on_its_own(tmp_path):
    """A method run in its own folder (``--method gcidm``) joins the ledger of the run that
    covers most, when preset and protocol match; not when the protocol differs."""
    import shutil

    import pandas as pd

    from reports import results

    src = RUNS / "results" / "table1-smoke"
    meta = json.loads((src / "meta.json").read_text())
    rows = pd.read_parquet(src / "episodes.parquet")
    for name, keep in (("main", rows.method != "gcidm"), ("gcidm", rows.method == "gcidm")):
        out = tmp_path / "results" / f"table1-smoke-{name}"
        shutil.copytree(src, out)
        rows[keep].to_parquet(out / "episodes.parquet")
        methods = [m for m in meta["methods"] if (m == "gcidm") == (name == "gcidm")]
        (out / "meta.json").write_text(json.dumps({**meta, "methods": methods}))
        seal_results(out)
    found = results.find(tmp_path)
    primary = results.tracks(found)["pixels"]["table1"]
    assert primary.name == "table1-smoke-main" and "gcidm" not in set(primary.df.method)
    df, names = results.ledger_rows(found, primary)
    assert names == ["table1-smoke-main", "table1-smoke-gcidm"]
    assert len(df) == len(rows) and set(df.method) == set(rows.method)
    other = tmp_path / "results" / "table1-smoke-gcidm" / "meta.json"
    changed = {**meta, "methods": ["gcidm"],
               "protocol": {**meta["protocol"], "eval.budget": 40}}
    other.write_text(json.dumps(changed))
    df, names = results.ledger_rows(results.find(tmp_path), primary)
    assert names == ["table1-smoke-main"] and "gcidm" not in set(df.method)


def test_a_results_folder_off_the_schema_is_one_line(tmp_path):
    """meta.json of another shape, or rows without their stage's columns: the reader says which
    field or columns (``reports.schema``), and ``harness report`` stops with that line, exit 2."""
    import shutil

    import pandas as pd
    from typer.testing import CliRunner

    from harness.cli import app
    from reports import results
    from reports.schema import ResultsMeta

    folder = tmp_path / "results" / "t1"
    shutil.copytree(RUNS / "results" / "table1-smoke", folder)
    good = json.loads((folder / "meta.json").read_text())
    assert results.read(folder).usable and ResultsMeta.model_validate(good)
    cases = [([1, 2], "holds list, not an object"),
             ({**good, "cells": []}, "cells: Input should be a valid dictionary"),
             ({**good, "seeds": ["zero"]}, "seeds.0: Input should be a valid integer"),
             ({k: v for k, v in good.items() if k != "stage"}, "stage: Field required"),
             ({**good, "extra_field": 1}, "extra_field: Extra inputs are not permitted")]
    for meta, why in cases:
        (folder / "meta.json").write_text(json.dumps(meta))
        assert why in results.read(folder).error, (why, results.read(folder).error)
    res = CliRunner().invoke(app, ["report", "--runs", str(tmp_path), "--out",
                                   str(tmp_path / "rep")])
    assert res.exit_code == 2 and "extra_field" in res.output and "Traceback" not in res.output
    (folder / "meta.json").write_text(json.dumps(good))
    df = pd.read_parquet(folder / "episodes.parquet").drop(columns=["success", "hard"])
    df.to_parquet(folder / "episodes.parquet")
    err = results.read(folder).error
    assert "episodes.parquet does not match the checksum in meta.json" in err
    seal_results(folder)
    err = results.read(folder).error
    assert err == "episodes.parquet lacks the columns success, hard of its stage"


def test_the_ledger_reads_the_run_that_covers_most(tmp_path):
    """Of several runs of one experiment and track, the ledger and Table 1 read the one with
    most methods, then most training seeds, whatever their folder names sort to."""
    import shutil

    from reports import results

    src = RUNS / "results" / "table1-smoke"
    meta = json.loads((src / "meta.json").read_text())
    assert len(meta["methods"]) > 2
    for name, methods, seeds in (("table1-smoke-a", meta["methods"][:2], [0, 1, 42]),
                                 ("table1-smoke-b", meta["methods"], [0]),
                                 ("table1-smoke-c", meta["methods"], [0, 1])):
        shutil.copytree(src, tmp_path / "results" / name)
        (tmp_path / "results" / name / "meta.json").write_text(
            json.dumps({**meta, "methods": methods, "seeds": seeds}))
    found = results.find(tmp_path)
    assert [rs.name for rs in found] == ["table1-smoke-c", "table1-smoke-b", "table1-smoke-a"]
    assert results.tracks(found)["pixels"]["table1"].name == "table1-smoke-c"


# --- the HTML report -------------------------------------------------------------------------------
def test_report_from_fixture(built):
    out, info = built
    assert info["heavy"] == [], f"the report imported {info['heavy']}"
    assert info["missing"] == [] and info["errors"] == []
    html = Path(info["index"]).read_text()
    assert html.count('src="data:image/png;base64,') == 11  # 6 figures + 3 episode + 2 decode
    assert 'src=""' not in html and "file://" not in html
    assert 'id="table-table1"' in html and 'id="table-published-table1"' in html
    assert 'class="published"' in html and "not our measurements" in html
    assert "No results yet" not in html
    for word in ("fixture00000", "cpu (fixture, 2 cores)", "goal_offset", "eval cube lewm s42",
                 "data.resolution", "rwm.loss_int", "PUBLISHED", "Configs that ran"):
        assert word in html, word
    # the claims ledger opens the report; the data section names the fixture's dataset
    assert html.index('id="claims"') < html.index('id="status"') < html.index('id="table1"')
    ledger = html.split('id="claims"')[1].split('id="status"')[0]
    assert "claims hold" in ledger and ">fails</span>" in ledger and ">holds</span>" in ledger
    # one track: one ledger, no track headings, every claim with its interval column
    assert ledger.count('class="results ledger"') == 1 and "Pixels (" not in html
    assert "95 % interval" in ledger and "bootstrap of 2000 replicates" in ledger
    assert ">inconclusive</span>" in ledger  # Cube: 72.5 [40.0, 95.0] against 95
    for word in ("RWM is above LeWM (CEM) on Cube, Reacher and TwoRoom", "pusht_expert",
                 "block 31 px", "Starts already solved", "state oracle", "Scaling"):
        assert word in html, word
    for stem in ("table1-smoke", "table3-smoke", "closeloop-smoke", "probes-smoke",
                 "scaling-smoke"):
        for ext in ("md", "tex", "html"):
            assert (out / f"{stem}.{ext}").stat().st_size > 0
    assert len(list(out.glob("*.png"))) >= 8
    assert json.loads((out / "report.json").read_text())["missing"] == []


def test_report_from_empty_runs_says_what_is_missing(tmp_path):
    from reports.html import EXPERIMENTS, build

    rep = build(tmp_path / "runs", tmp_path / "out")
    assert set(rep.missing) == set(EXPERIMENTS) | {"strips", "decode"}
    assert rep.present == []
    html = rep.index.read_text()
    assert html.count("No results yet") >= len(EXPERIMENTS)
    for exp in EXPERIMENTS:
        assert f"harness run {exp}" in html
    assert 'id="table-published-table1"' in html and "95.44 ± 0.69" in html and "69.17" in html


def _track_runs(root: Path) -> Path:
    """A runs folder with the fixture's Table 1 as a quick and a smoke run (pixels) and a state
    run: rwm, lewm, gcidm, the state oracle and the GC policy on the true state, no floors."""
    import shutil

    src = RUNS / "results" / "table1-smoke"
    for name, preset in (("table1-quick", "quick"), ("table1-smoke", "smoke"),
                         ("table1-state", "state")):
        dst = root / "results" / name
        shutil.copytree(src, dst)
        meta = json.loads((dst / "meta.json").read_text())
        df = pd.read_parquet(dst / "episodes.parquet").assign(preset=preset)
        if preset == "state":
            oracle = df[df.method == "oracle"]
            gc = oracle.assign(method="oracle_gc", success=oracle["success"]
                               & (oracle["episode"] % 3 > 0),
                               cell=oracle["cell"].str.replace("-oracle-", "-oracle_gc-"))
            df = pd.concat([df[df.method.isin(["rwm", "lewm", "gcidm", "oracle"])], gc],
                           ignore_index=True)
            meta["methods"] = ["rwm", "lewm", "gcidm", "oracle", "oracle_gc"]
            meta["cells"] = {k: v for k, v in meta["cells"].items()
                             if v["method"] in meta["methods"]}
        df.to_parquet(dst / "episodes.parquet", index=False)
        (dst / "meta.json").write_text(json.dumps({**meta, "preset": preset}))
        seal_results(dst)
    return root


def test_state_track_table1_has_its_ceilings_and_borrowed_floors():
    from reports import tables

    quick = _read("table1-smoke")
    state = quick[quick.method.isin(["rwm", "lewm", "gcidm", "oracle"])]
    state = pd.concat([state, state[state.method == "oracle"].assign(method="oracle_gc")])
    spec = tables.table1_spec(state, floors=quick, floors_from="table1-quick")
    titles = [b.title for b in spec.blocks]
    assert "Ceilings: the true state as the latent, measured (all goals)" in titles
    ceiling = next(b for b in spec.blocks if b.title.startswith("Ceilings"))
    assert [r[:2] for r in ceiling.rows] == [["state oracle", "RWM plan + IDM on the true state"],
                                             ["GC state oracle", "GC policy on the true state"]]
    floors = next(b for b in spec.blocks if "floors" in b.title)
    assert floors.title == ("Reference floors, measured in table1-quick (they use no "
                            "observation) (all goals)")
    assert [r[0] for r in floors.rows] == ["random actions", "no-op"]
    own = next(b for b in tables.table1_spec(quick).blocks if "floors" in b.title)
    assert floors.rows == own.rows  # the same numbers as in the pixel table
    # rows with floors of their own keep them; no floors anywhere: no floor block
    assert [b.title for b in tables.table1_spec(quick, floors=quick).blocks] == [
        b.title for b in tables.table1_spec(quick).blocks]
    assert not any("floors" in b.title for b in tables.table1_spec(state).blocks)


def test_report_has_a_ledger_and_a_table1_per_track(tmp_path):
    """A state-preset results folder beside pixel ones: two claims ledgers (the best pixel
    preset's and the state one's) and Table 1 per track under its heading, each with its
    oracle rows and floors."""
    from reports.html import build

    rep = build(_track_runs(tmp_path / "runs"), tmp_path / "out")
    assert rep.errors == [] and "table1" in rep.present
    html = rep.index.read_text()
    ledger = html.split('id="claims"')[1].split('id="status"')[0]
    assert ledger.count('class="results ledger"') == 2
    assert ledger.index(">Pixels (quick)</h3>") < ledger.index(">State (state)</h3>")
    assert 'id="ledger-pixels"' in ledger and 'id="ledger-state"' in ledger
    assert "table1-quick (preset quick)" in ledger and "table1-state (preset state)" in ledger
    assert ledger.count("claims hold") == 2 and "table1-smoke" not in ledger
    part = html.split('<section class="part" id="table1">')[1].split("</section>")[0]
    assert part.count('id="table-table1') == 3  # table-table1, table-table1-2, -3
    ids = re.findall(r'<[^>]*?\sid="([^"]+)"', html)
    assert len(ids) == len(set(ids))  # every element id once in the page
    i, j, k = (part.index(x) for x in ("Pixels (quick): table1-quick", "State (state): "
                                       "table1-state", ">table1-smoke <small>"))
    assert i < j < k  # each track's Table 1, then the other runs
    pixels, state = part[i:j], part[j:k]
    assert "Ceiling: RWM&#x27;s planner and IDM on the true state" in pixels
    assert "Reference floors, measured (all goals)" in pixels
    assert "GC state oracle" in state and "GC policy on the true state" in state
    assert "Ceilings: the true state as the latent" in state
    assert "Reference floors, measured in table1-quick" in state
    assert "GC state oracle" not in pixels


def test_report_survives_a_corrupt_result(tmp_path):
    from reports.html import build

    bad = tmp_path / "runs" / "results" / "table1-quick"
    bad.mkdir(parents=True)
    meta = json.loads((RUNS / "results" / "table1-smoke" / "meta.json").read_text())
    (bad / "meta.json").write_text(json.dumps({**meta, "preset": "quick"}))
    (bad / "episodes.parquet").write_bytes(b"not a parquet file")
    rep = build(tmp_path / "runs", tmp_path / "out")
    assert "table1" in rep.missing
    assert rep.errors and "table1-quick" in rep.errors[0]
    assert "does not match the checksum" in rep.index.read_text()
    seal_results(bad)  # written so by its writer: unreadable, said so
    rep = build(tmp_path / "runs", tmp_path / "out2")
    assert "unreadable" in rep.index.read_text()


def test_cli_report_command(tmp_path):
    """The real ``harness report`` command, on an empty runs folder and on the fixture."""
    import shutil

    from typer.testing import CliRunner

    from harness.cli import app

    (tmp_path / "empty").mkdir()  # a runs folder that does not exist is an error (test_faults)
    res = CliRunner().invoke(app, ["report", "--runs", str(tmp_path / "empty")])
    assert res.exit_code == 0, res.output
    assert f"report: {tmp_path / 'empty' / 'report' / 'index.html'}" in res.output
    assert "missing (no results yet): Table 1" in res.output
    assert (tmp_path / "empty" / "report" / "index.html").exists()
    runs = tmp_path / "fixture"
    shutil.copytree(RUNS, runs)
    res = CliRunner().invoke(app, ["report", "--runs", str(runs), "--out",
                                   str(tmp_path / "elsewhere")])
    assert res.exit_code == 0 and (tmp_path / "elsewhere" / "index.html").exists()
    assert "present: Table 1" in res.output and "missing" not in res.output


def test_large_images_are_embedded_downscaled(tmp_path):
    import base64
    import io

    import numpy as np
    from PIL import Image

    from reports import html

    p = tmp_path / "big.png"
    Image.fromarray(np.random.default_rng(0).integers(0, 255, (300, 2000, 3), dtype=np.uint8)
                    ).save(p)
    assert p.stat().st_size > html.EMBED_MAX_BYTES
    uri = html.data_uri(p)
    im = Image.open(io.BytesIO(base64.b64decode(uri.split(",", 1)[1])))
    assert im.width == html.EMBED_MAX_WIDTH and im.height == 210


def test_report_reads_a_read_only_runs_folder(tmp_path):
    """``harness report --runs R --out O`` with R read-only (a shared or archived folder): it
    writes nothing under R (checked file by file, also where root ignores the permissions)."""
    import os
    import shutil
    import stat

    from typer.testing import CliRunner

    from harness.cli import app

    runs = tmp_path / "runs"
    shutil.copytree(RUNS, runs)

    def snapshot():
        return {p: (p.stat().st_size, p.stat().st_mtime_ns) for p in runs.rglob("*")}

    before = snapshot()
    paths = sorted(before, key=lambda p: len(p.parts), reverse=True) + [runs]
    for p in paths:
        p.chmod(0o555 if p.is_dir() else 0o444)
    try:
        r = CliRunner().invoke(app, ["report", "--runs", str(runs), "--out", str(tmp_path / "o")])
        assert r.exit_code == 0, r.output
        assert (tmp_path / "o" / "index.html").is_file()
        assert snapshot() == before
    finally:
        for p in [runs, *sorted(before, key=lambda p: len(p.parts))]:
            p.chmod(p.stat().st_mode | stat.S_IWUSR | (stat.S_IXUSR if p.is_dir() else 0))
    assert os.access(runs, os.W_OK)


def test_cost_rows_sum_what_the_artifacts_recorded(tmp_path):
    """The report's cost of a results folder: collection from the datasets, training from the
    models (once per model, by training seed), evaluation from the episodes' wall times."""
    from reports.html import cost_rows, protocol_rows
    from reports.results import ResultSet

    meta = {"datasets": {"datasets/a": {"collect_wall_s": 120.0}, "datasets/b": {}},
            "cells": {"x-rwm-s0": {"seed": 0, "model": {"folder": "models/r0", "wall_s": 600.0}},
                      "x-rwm-s1": {"seed": 1, "model": {"folder": "models/r1", "wall_s": 300.0}},
                      "x-gcidm-s0": {"seed": 0, "model": {"folder": "models/g0", "wall_s": 60.0}},
                      "x-random-s0": {"seed": 0}}}
    df = pd.DataFrame({"wall_s": [1.5, 1.5, 3.0]})
    rows = dict(cost_rows(ResultSet(tmp_path, meta, df)))
    assert rows["collection, recorded"] == "2.0 min over 1 dataset(s)"
    assert rows["training, recorded"].startswith("16.0 min over 3 model(s)")
    assert "seed 0: 11.0 min" in rows["training, recorded"]
    assert rows["evaluation episodes, recorded"].startswith("0.1 min over 3 episodes")
    assert rows["recorded times, summed"].startswith("18.1 min")
    assert ("recorded times, summed", rows["recorded times, summed"]) in protocol_rows(
        ResultSet(tmp_path, meta, df))
    assert cost_rows(ResultSet(tmp_path, {}, None)) == []


def test_unique_ids_keeps_the_first_and_numbers_the_rest():
    from reports.html import unique_ids

    html = ('<p id="a">x</p><table class="t" id="a"></table><div id="b"></div>'
            '<i id="a-2"></i><span id="a"></span> id="a" in text')
    out = unique_ids(html)
    assert re.findall(r'<[^>]*?\sid="([^"]+)"', out) == ["a", "a-3", "b", "a-2", "a-4"]
    assert out.endswith(' id="a" in text')  # text outside a tag is left alone
    assert unique_ids(out) == out
