"""Plug-ins (``envs.plugins``, docs/plugins.md): methods and envs that installed packages register
through entry points, the example package ``examples/rwm_gcbc``, outside policies
(``harness eval --policy``), and what a broken plug-in does.

Each test "installs" a package the way pip does, for the subprocess it runs only: a
``<name>-<version>.dist-info`` folder (METADATA, entry_points.txt, top_level.txt) on its
PYTHONPATH beside the package's code, so nothing is installed into the test session's own
environment and "uninstalling" is leaving the folder off the path.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).parent.parent
EXAMPLE = ROOT / "examples" / "rwm_gcbc"


def _dist(site: Path, name: str, version: str, top: str, entry_points: dict[str, dict[str, str]]
          ) -> Path:
    """A distribution's metadata folder in ``site``, as pip would write it."""
    d = site / f"{name.replace('-', '_')}-{version}.dist-info"
    d.mkdir(parents=True)
    (d / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {name}\nVersion: {version}\n")
    (d / "top_level.txt").write_text(f"{top}\n")
    (d / "entry_points.txt").write_text("".join(
        f"[{group}]\n" + "".join(f"{k} = {v}\n" for k, v in eps.items()) + "\n"
        for group, eps in entry_points.items()))
    return site


def _example_site(tmp_path: Path) -> list[Path]:
    """The example plug-in "installed": its metadata and its code on the path."""
    site = _dist(tmp_path / "site", "rwm-gcbc", "0.1.0", "rwm_gcbc",
                 {"rwm_harness.methods": {"gcbc": "rwm_gcbc:METHOD"}})
    return [site, EXAMPLE]


def _results(runs: Path) -> list[Path]:
    """The results folders of a runs folder (not their lock files)."""
    return sorted(f for f in (runs / "results").iterdir() if (f / "meta.json").exists())


def _harness(*args, paths=(), timeout=900):
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(str(p) for p in [*paths, ROOT])}
    return subprocess.run([sys.executable, "-m", "harness.cli", *map(str, args)], cwd=ROOT,
                          env=env, capture_output=True, text=True, timeout=timeout)


def test_methods_and_envs_list_the_plugins_with_their_package(tmp_path):
    paths = _example_site(tmp_path)
    r = _harness("methods", paths=paths)
    assert r.returncode == 0, r.stderr
    line = next(x for x in r.stdout.splitlines() if x.startswith("gcbc"))
    assert "plug-in rwm-gcbc==0.1.0" in line and "section gcbc" in line
    assert any(x.startswith("rwm ") and "built-in" in x for x in r.stdout.splitlines())
    r = _harness("methods")  # not installed: only the built-in ones
    assert r.returncode == 0 and "gcbc" not in r.stdout
    r = _harness("config", "--env", "tworoom", "--preset", "smoke", paths=paths)
    assert r.returncode == 0 and "gcbc" in r.stdout and "hindsight goals" in r.stdout


def test_a_broken_plugin_is_one_line_and_the_builtins_still_run(tmp_path):
    site = tmp_path / "site"
    (tmp_path / "code").mkdir()
    (tmp_path / "code" / "bad_plugin.py").write_text(
        "from models.methods import Method\n"
        "DUP = Method('rwm', 'x:y', 'x:z', 'rwm')\n"
        "NOSECTION = Method('mine', 'x:y', 'x:z', 'mine')\n")
    _dist(site, "bad-plugin", "0.0.1", "bad_plugin", {
        "rwm_harness.methods": {"gone": "no_such_module:METHOD", "dup": "bad_plugin:DUP",
                                "mine": "bad_plugin:NOSECTION", "notone": "json:dumps"},
        "rwm_harness.envs": {"badenv": "bad_plugin:DUP"}})
    paths = [site, tmp_path / "code"]
    r = _harness("methods", paths=paths)
    assert r.returncode == 2
    errors = [x for x in r.stderr.splitlines() if x.startswith("error:")]
    assert len(errors) == 5 and all("bad-plugin==0.0.1" in x for x in errors)
    text = "\n".join(errors)
    assert "cannot be imported" in text and "pip uninstall bad-plugin" in text
    assert "the name 'rwm' is taken" in text and "needs its section_class" in text
    assert "expected models.methods.Method, got function" in text
    assert "expected envs.plugins.EnvPlugin, got Method" in text
    assert "rwm " in r.stdout  # the built-in rows are still there
    r = _harness("envs", paths=paths)
    assert r.returncode == 2 and "pusht" in r.stdout
    # any other command warns, and runs the built-in rows
    r = _harness("config", "--env", "tworoom", "--preset", "smoke", paths=paths)
    assert r.returncode == 0 and r.stderr.count("warning: plug-in") == 5
    # naming the broken plug-in: its line, exit 2
    r = _harness("eval", "--env", "tworoom", "--preset", "smoke", "--method", "gone",
                 "--runs", tmp_path / "runs", paths=paths)
    assert r.returncode == 2 and "error: plug-in 'gone' of bad-plugin==0.0.1" in r.stderr
    assert "Traceback" not in r.stderr


ENV_PLUGIN = '''
from dataclasses import replace

from envs.plugins import EnvPlugin
from envs.tworoom import TwoRoom


class NarrowRoom(TwoRoom):
    """TwoRoom with a door a quarter as wide."""

    spec_info = replace(TwoRoom.spec_info, name="narrowroom", env_id="rwm-plugin/narrowroom-v0")

    def __init__(self, resolution=64, render_mode="rgb_array", **kwargs):
        super().__init__(resolution, render_mode, door_half_extent=4.0, **kwargs)


ENV = EnvPlugin("narrowroom", "narrow_env:NarrowRoom",
                {"expert": "envs.tworoom:TwoRoomNoisyExpert"}, "expert",
                motion=(("agent", (0, 1), "linear", "px"),))
'''


def test_an_env_plugin_runs_the_protocol(tmp_path):
    (tmp_path / "code").mkdir()
    (tmp_path / "code" / "narrow_env.py").write_text(ENV_PLUGIN)
    site = _dist(tmp_path / "site", "narrow-env", "1.2.0", "narrow_env",
                 {"rwm_harness.envs": {"narrowroom": "narrow_env:ENV"}})
    paths = [site, tmp_path / "code"]
    r = _harness("envs", paths=paths)
    assert r.returncode == 0, r.stderr
    assert "narrowroom   plug-in narrow-env==1.2.0" in r.stdout
    runs = tmp_path / "runs"
    r = _harness("eval", "--env", "narrowroom", "--preset", "smoke", "--method", "oracle",
                 "--runs", runs, paths=paths)
    assert r.returncode == 0, r.stderr
    import pandas as pd

    (folder,) = _results(runs)
    df = pd.read_parquet(folder / "episodes.parquet")
    assert set(df["env"]) == {"narrowroom"} and len(df) == 4
    assert set(df["plugin"]) == {"narrow-env==1.2.0"}
    meta = json.loads((folder / "meta.json").read_text())
    (facts,) = meta["datasets"].values()
    assert facts["env"] == "narrowroom" and "agent" in json.dumps(facts["provenance"])
    (data,) = [d for d in (runs / "datasets").iterdir() if d.is_dir()]
    assert data.name.startswith("narrowroom-")


@pytest.mark.slow
def test_the_example_plugin_beside_rwm_and_uninstalled(tmp_path):
    """The example package's method runs through table1 beside RWM (rows, strips, report
    entry), through a sweep and as an outside policy; without the package the built-in table
    is the same."""
    import pandas as pd

    paths = _example_site(tmp_path)
    runs = tmp_path / "runs"
    r = _harness("run", "table1", "--preset", "smoke", "--env", "tworoom", "--method", "rwm",
                 "--method", "gcbc", "--runs", runs, paths=paths)
    assert r.returncode == 0, r.stderr
    assert "plug-in rwm-gcbc==0.1.0" in r.stdout
    (folder,) = _results(runs)
    df = pd.read_parquet(folder / "episodes.parquet")
    assert set(df["method"]) == {"rwm", "gcbc", "random", "noop"}
    g = df[df["method"] == "gcbc"]
    assert len(g) == 4 and set(g["plugin"]) == {"rwm-gcbc==0.1.0"}
    assert "plugin" not in df[df["method"] == "rwm"].dropna(axis=1, how="all")
    meta = json.loads((folder / "meta.json").read_text())
    assert (folder / meta["cells"]["tworoom-gcbc-s0"]["strip"]).exists()
    model = next((runs / "models").glob("tworoom-gcbc-s0-*"))
    assert json.loads((model / "config.json").read_text())["gcbc"] == {"segment": 4,
                                                                       "hidden": 256}
    r = _harness("report", "--runs", runs, "--out", tmp_path / "report", paths=paths)
    assert r.returncode == 0, r.stderr
    assert "plug-in rwm-gcbc==0.1.0" in (tmp_path / "report" / "index.html").read_text()

    # a sweep whose objective is the plug-in's SR
    r = _harness("sweep", "--study", "seeds", "--preset", "smoke", "--env", "tworoom",
                 "--method", "gcbc", "--n-trials", "1", "--workers", "1", "--runs", runs,
                 paths=paths)
    assert r.returncode == 0, r.stderr + r.stdout
    assert "method gcbc" in r.stdout

    # an outside policy, untrained here, marked external
    r = _harness("eval", "--env", "tworoom", "--preset", "smoke", "--policy",
                 "rwm_gcbc.greedy:toward_goal", "--runs", runs, paths=paths)
    assert r.returncode == 0, r.stderr
    assert "external policy rwm_gcbc.greedy:toward_goal" in r.stdout
    ext = next(f for f in _results(runs)
               if "external" in json.loads((f / "meta.json").read_text())["methods"])
    e = pd.read_parquet(ext / "episodes.parquet")
    assert set(e["external_policy"]) == {"rwm_gcbc.greedy:toward_goal"}
    assert set(e["plugin"]) == {"rwm-gcbc==0.1.0"}

    # uninstalled: the built-in rows of the same command are the same rows, in the same folder
    r = _harness("run", "table1", "--preset", "smoke", "--env", "tworoom", "--method", "rwm",
                 "--runs", runs, paths=paths)
    assert r.returncode == 0, r.stderr
    with_plugin = {f.name: pd.read_parquet(f / "episodes.parquet")
                   for f in _results(runs)}
    r = _harness("run", "table1", "--preset", "smoke", "--env", "tworoom", "--method", "rwm",
                 "--runs", runs)
    assert r.returncode == 0, r.stderr
    (plain,) = [f for f in _results(runs)
                if json.loads((f / "meta.json").read_text())["methods"] == ["rwm", "random",
                                                                          "noop"]]
    keep = ["method", "eval_seed", "episode", "start_row", "success", "final_distance"]
    a = with_plugin[plain.name][keep].reset_index(drop=True)
    b = pd.read_parquet(plain / "episodes.parquet")[keep].reset_index(drop=True)
    assert a.equals(b)
    r = _harness("run", "table1", "--preset", "smoke", "--env", "tworoom", "--method", "gcbc",
                 "--runs", runs)
    assert r.returncode == 2 and "unknown method 'gcbc'" in r.stderr
