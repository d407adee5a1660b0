"""reports.failures: which part of the success test failed episodes miss, and disturbed goals,
on hand-made rows with known answers; its tolerance table mirrors the envs' SUCCESS_PARTS."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from reports import failures as F

A = math.pi / 9


def _rows(env: str, method: str, eps: list[tuple]) -> list[dict]:
    """``eps``: (success, {part: final error}, {part: start error}) per episode."""
    out = []
    for i, (ok, end, start) in enumerate(eps):
        out.append({"env": env, "method": method, "train_seed": 0, "eval_seed": 0, "episode": i,
                    "cell": f"{env}-{method}", "tag": "", "success": ok, "hard": True,
                    **{f"err_{p}": v for p, v in end.items()},
                    **{f"err0_{p}": v for p, v in start.items()}})
    return out


def _pusht(pos, agent, block, angle):
    return {"pos": pos, "agent": agent, "block": block, "angle": angle}


FAR = _pusht(100.0, 50.0, 80.0, 1.0)  # start error of a hard goal
PUSHT = [
    (True, _pusht(5.0, 3.0, 4.0, 0.1), FAR),
    (False, _pusht(50.0, 45.0, 10.0, 0.1), _pusht(30.0, 29.0, 5.0, 0.05)),  # misses pos only
    (False, _pusht(10.0, 5.0, 8.0, 1.0), _pusht(25.0, 24.0, 5.0, 0.1)),  # angle only: disturbed
    (False, _pusht(60.0, 20.0, 55.0, 2.0), _pusht(25.0, 22.0, 10.0, 0.2)),  # both: disturbed
    (False, _pusht(30.0, 15.0, 25.0, 0.3), FAR),  # pos only
]
CUBE = [
    (True, {"cube": 0.01}, {"cube": 0.2}),
    (False, {"cube": 0.1}, {"cube": 0.02}),  # in place at the start, disturbed
    (False, {"cube": 0.04}, {"cube": 0.04}),  # exactly at the tolerance: within (inclusive)
]


@pytest.fixture
def df() -> pd.DataFrame:
    rows = _rows("pusht", "rwm", PUSHT) + _rows("cube", "rwm", CUBE)
    rows += _rows("pusht", "noop", [(False, FAR, FAR)] * 2)
    rows += [{"env": "libero_goal", "method": "rwm", "success": False, "hard": True}]
    return pd.DataFrame(rows)


def test_tolerances_mirror_the_envs_success_parts():
    from envs import ENVS, env_class

    assert set(F.TOLERANCES) == set(ENVS)
    for name in ENVS:
        cls = env_class(name)
        assert F.TOLERANCES[name] == cls.SUCCESS_PARTS, name
        assert F.RULE[name] == cls.SUCCESS_RULE, name
        assert F.INCLUSIVE[name] == cls.SUCCESS_INCLUSIVE, name
        assert set(F.UNITS[name]) == set(F.PART_LABEL[name]) == set(cls.SUCCESS_PARTS), name
        for group, parts in F.GROUPS.get(name, {}).items():
            assert set(parts) <= set(cls.SUCCESS_PARTS), (name, group)
        assert F.EASY[name] in {*cls.SUCCESS_PARTS, *F.GROUPS.get(name, {})}, name
        for p in cls.SUCCESS_PARTS:
            assert p.isidentifier() and p == p.lower(), p


def test_failure_table_known_answers(df):
    ft = F.failure_table(df)
    assert list(ft.columns) == ["env", "method", "part", "rule", "tol", "episodes", "failures",
                                "missed", "miss_share", "only_share", "median_err"]
    assert list(ft.drop_duplicates(["env", "method"])[["env", "method"]].itertuples(
        index=False, name=None)) == [("pusht", "rwm"), ("pusht", "noop"), ("cube", "rwm")]
    p = ft[(ft.env == "pusht") & (ft.method == "rwm")].set_index("part")
    assert list(p.index) == ["pos", "agent", "block", "angle"]
    assert (p.episodes == 5).all() and (p.failures == 4).all()
    assert p.rule.to_dict() == {"pos": True, "agent": False, "block": False, "angle": True}
    assert p.tol.to_dict() == {"pos": 20.0, "agent": 20.0, "block": 20.0, "angle": A}
    assert p.missed.to_dict() == {"pos": 3, "agent": 2, "block": 2, "angle": 2}  # agent 20: out
    assert p.miss_share.to_dict() == {"pos": 0.75, "agent": 0.5, "block": 0.5, "angle": 0.5}
    assert p.only_share["pos"] == 0.5 and p.only_share["angle"] == 0.25
    assert np.isnan(p.only_share["agent"]) and np.isnan(p.only_share["block"])
    assert p.median_err["pos"] == 40.0 and p.median_err["angle"] == pytest.approx(0.65)
    c = ft[ft.env == "cube"].set_index("part")
    assert c.loc["cube", "failures"] == 2 and c.loc["cube", "missed"] == 1
    assert c.loc["cube", "miss_share"] == 0.5 and c.loc["cube", "median_err"] == 0.07
    n = ft[(ft.env == "pusht") & (ft.method == "noop")].set_index("part")
    assert (n.miss_share == 1.0).all() and n.only_share["pos"] == 0.0


def test_disturbed_known_answers(df):
    d = F.disturbed(df)
    assert list(d.columns) == ["env", "method", "group", "parts", "episodes", "in_place",
                               "disturbed", "share"]
    p = d[(d.env == "pusht") & (d.method == "rwm")].set_index("group")
    assert list(p.index) == ["pos", "agent", "block", "angle", "block_pose"]
    assert p.loc["block_pose", "parts"] == "block+angle"
    assert p.loc["block_pose", "in_place"] == 3 and p.loc["block_pose", "disturbed"] == 2
    assert p.loc["block_pose", "share"] == pytest.approx(2 / 3)
    assert p.loc["pos", "in_place"] == 0 and np.isnan(p.loc["pos", "share"])
    assert p.loc["angle", "in_place"] == 3 and p.loc["angle", "disturbed"] == 2
    c = d[d.env == "cube"].set_index("group")
    assert c.loc["cube", "in_place"] == 2 and c.loc["cube", "disturbed"] == 1


def test_tolerances_argument_overrides_the_default(df):
    tol = {"pusht": {**F.TOLERANCES["pusht"], "angle": 1.5}}
    p = F.failure_table(df, tolerances=tol)
    assert set(p.env) == {"pusht"}
    assert p.set_index(["method", "part"]).loc[("rwm", "angle"), "missed"] == 1


def test_summary_names_the_part_that_fails_most(df):
    s = F.summary(df).set_index(["env", "method"])
    r = s.loc[("pusht", "rwm")]
    assert r.top_part == "pos" and r.top_share == 0.75
    assert r.easy_group == "block_pose" and r.easy_in_place == 3
    assert r.text == ("PushT, RWM: 75 % of 4 failures miss the agent and block position (the "
                      "block position alone: 50 %, the agent position alone: 50 %); 67 % of 3 "
                      "goals with the block already in place disturbed")
    assert s.loc[("cube", "rwm")].text == ("Cube, RWM: 50 % of 2 failures miss the cube "
                                           "position; 50 % of 2 goals with the cube already in "
                                           "place disturbed")
    ok = pd.DataFrame(_rows("cube", "rwm", CUBE[:1]))
    assert F.summary(ok).text.tolist() == ["Cube, RWM: no failures in 1 episode"]


def test_old_rows_without_error_columns_are_left_out(df):
    old = pd.DataFrame({"env": ["pusht"] * 3, "method": ["rwm"] * 3, "success": [False] * 3})
    assert F.failure_table(old).empty and F.disturbed(old).empty and F.summary(old).empty
    assert F.html(old) == ""
    both = pd.concat([df, old], ignore_index=True)  # old rows beside new ones: same answers
    pd.testing.assert_frame_equal(F.failure_table(both), F.failure_table(df))
    pd.testing.assert_frame_equal(F.disturbed(both), F.disturbed(df))


def test_html_fragment(df):
    h = F.html(df)
    assert h.startswith('<table class="results" id="table-failures">')
    assert "<caption>Why episodes fail." in h and h.count("<tr>") == 1 + 3
    assert "angle 50 % (0.65 rad; tol 0.349)" in h and "<i>agent 50 %" in h
    assert "block+angle 67 % of 3" in h and '<ul class="notes">' in h and "of 0" not in h
    assert "libero" not in h.lower()
