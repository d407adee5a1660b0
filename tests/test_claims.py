"""The claims ledger: verdicts and their bootstrap intervals from hand-made result tables."""

import numpy as np
import pandas as pd
import pytest

from reports import bootstrap
from reports.claims import (
    FAILS,
    HOLDS,
    INCONCLUSIVE,
    NOT_MEASURED,
    Claim,
    ledger,
    summary,
    verdict_all,
)


def _episodes(rates: dict[tuple, float], n: int = 20, seeds: dict[int, float] | None = None) -> pd.DataFrame:
    """Episode rows with the given success rate per (env, method[, tag]) key, 2 eval seeds of
    ``n`` episodes each (the first ones succeed); training seed 0, or the training seeds of
    ``seeds``, each with its offset added to the rate."""
    rows = []
    for key, sr in rates.items():
        env, method = key[0], key[1]
        for ts, offset in (seeds or {0: 0.0}).items():
            k = int(round(min(1.0, max(0.0, sr + offset)) * n))
            for es, i in ((es, i) for es in (0, 1) for i in range(n)):
                row = dict(env=env, method=method, train_seed=ts, eval_seed=es, episode=i,
                           success=i < k, hard=True, wall_s=0.01 if method == "rwm" else 0.5)
                if len(key) > 2:
                    row["tag"] = key[2]
                    row["loss_int"] = "int" in str(key[2]).split("+") or key[2] == "all"
                    if str(key[2]).startswith("h"):
                        row["h"] = int(key[2][1:])
                rows.append(row)
    return pd.DataFrame(rows)


def _by_claim(claims):
    return {c.claim.split(" (")[0]: c for c in claims}


def test_nothing_measured_is_said_so():
    claims = ledger({})
    assert claims and all(c.verdict == NOT_MEASURED for c in claims)
    assert summary(claims).startswith("0 of")


def test_table1_claims():
    """Clear cases (400 episodes per eval seed: intervals of a few points) keep the verdicts
    of the point estimates."""
    rates = {("pusht", "rwm"): 0.95, ("cube", "rwm"): 0.6, ("reacher", "rwm"): 1.0,
             ("tworoom", "rwm"): 0.9}
    for e in ("pusht", "cube", "reacher", "tworoom"):
        rates[(e, "lewm")] = 0.5
        rates[(e, "gcidm")] = 0.7
    rates[("tworoom", "gcidm")] = 1.0  # above RWM there: the GC-IDM ordering fails
    c = _by_claim(ledger({"table1": _episodes(rates, n=400)}))
    pusht = c["RWM reaches the paper's SR on pusht"]
    assert pusht.verdict == HOLDS  # 95 [93.5, 96.5] >= 95.44 - 5
    assert 90.44 < pusht.interval[0] < 95 < pusht.interval[1] < 97
    assert pusht.interval_text.startswith("95.0 [") and "episodes only" in pusht.interval_text
    assert c["RWM reaches the paper's SR on cube"].verdict == FAILS  # 60 < 100 - 5
    assert c["RWM is above LeWM"].verdict == HOLDS  # cube 60 > 50 and the others
    gc = c["RWM is above GC-IDM on Cube, Reacher and TwoRoom"]
    assert gc.verdict == FAILS
    assert gc.interval[1] < 0 and "tworoom -10.0 [" in gc.interval_text  # the deciding one
    assert c["RWM's plan is far cheaper than LeWM's CEM"].verdict == HOLDS  # 50x
    assert "50x" in c["RWM's plan is far cheaper than LeWM's CEM"].ours
    assert c["RWM's plan is far cheaper than LeWM's CEM"].interval is None


def test_table3_and_closeloop_claims():
    # the oracle's rows beside RWM's (Table 3 trains both per loss set) must not count
    t3 = _episodes({("pusht", "rwm", "int"): 0.9, ("pusht", "rwm", "int+enc"): 0.9,
                    ("pusht", "rwm", "int+consist"): 0.6, ("pusht", "rwm", "all"): 0.9,
                    ("pusht", "rwm", "enc+consist"): 0.5, ("pusht", "oracle", "int"): 0.1,
                    ("pusht", "oracle", "enc+consist"): 0.9}, n=400)
    cl = _episodes({("pusht", "rwm", "h5"): 0.9, ("pusht", "rwm", "h25"): 0.6,
                    ("cube", "rwm", "h5"): 0.8, ("cube", "rwm", "h25"): 0.8}, n=400)
    c = _by_claim(ledger({"table3": t3, "closeloop": cl}))
    t3c = c["Every loss set with L_int is at least 20 points above enc+consist on PushT"]
    assert t3c.verdict == FAILS and "smallest gap 10.0" in t3c.ours  # int+consist: 60 - 50
    assert t3c.interval[1] < 20 and "int+consist +10.0 [" in t3c.interval_text
    loop = c["Macro SR falls from h=5 to h=25"]
    assert loop.verdict == HOLDS and loop.interval[0] > 0  # 85 > 70
    assert "h=5 85.0, h=25 70.0" in loop.ours and "h=5 minus h=25 +15.0 [" in loop.interval_text
    # with 10 episodes per eval seed the same gaps are too uncertain to decide
    few = _episodes({("pusht", "rwm", "int"): 0.9, ("pusht", "rwm", "enc+consist"): 0.6}, n=10)
    t3c = _by_claim(ledger({"table3": few}))[
        "Every loss set with L_int is at least 20 points above enc+consist on PushT"]
    assert t3c.verdict == INCONCLUSIVE and t3c.interval[0] < 20 < t3c.interval[1]


def test_probe_claim():
    rows = []
    for env in ("pusht", "cube"):
        for method, r2 in (("rwm", 0.8), ("lewm", 0.85)):
            for probe, eval_on in (("state", "z"), ("action", "z_z")):
                rows.append(dict(env=env, method=method, probe=probe, eval_on=eval_on,
                                 split="val", r2=r2 - (0.3 if probe == "action" and
                                                       method == "rwm" else 0)))
                rows.append(dict(env=env, method=method, probe=probe, eval_on=eval_on,
                                 split="train", r2=np.nan))
    c = _by_claim(ledger({"probes": pd.DataFrame(rows)}))
    claim = c["RWM's frozen-encoder probes are comparable to LeWM's"]
    assert claim.verdict == FAILS  # the action probe is 0.35 below
    assert "state R^2 RWM 0.80 vs LeWM 0.85" in claim.ours


def test_planning_cost_reads_the_planners_time_when_rows_have_it():
    """With ``plan_s`` the claim compares the time inside the planners, not the episodes' wall
    time (which both methods spend mostly simulating)."""
    from reports.claims import planning_cost

    d = _episodes({("pusht", "rwm"): 0.5, ("pusht", "lewm"): 0.5})
    d["wall_s"] = 1.0  # the simulation dominates: a wall-time ratio of 1
    d["plan_s"] = np.where(d["method"] == "rwm", 0.002, 0.3)
    c = planning_cost(d)
    assert c.verdict == HOLDS and "150x" in c.ours and "planning" in c.ours
    d["plan_s"] = np.where(d["method"] == "rwm", 0.1, 0.3)  # 3x: fails
    assert planning_cost(d).verdict == FAILS
    assert planning_cost(d.drop(columns="plan_s")).verdict == FAILS  # wall time: 1x
    # older rows (no plan_s) beside newer ones: the timed rows decide
    d["plan_s"] = np.where(d["method"] == "rwm", 0.002, 0.3)
    old = d.assign(env="cube", plan_s=np.nan)
    assert "150x" in planning_cost(pd.concat([d, old], ignore_index=True)).ours


# --- intervals and the three verdicts -----------------------------------------------------------
def test_verdicts_follow_the_interval_not_the_point():
    """10 episodes per eval seed: SR near the rule's threshold is inconclusive, far from it on
    either side holds or fails; one training seed: the interval is over episodes only."""
    rates = {("pusht", "rwm"): 0.9, ("cube", "rwm"): 1.0, ("reacher", "rwm"): 0.5,
             ("tworoom", "rwm"): 1.0, ("cube", "lewm"): 0.8, ("reacher", "lewm"): 0.1,
             ("tworoom", "lewm"): 0.2}
    c = _by_claim(ledger({"table1": _episodes(rates, n=10)}))
    pusht = c["RWM reaches the paper's SR on pusht"]  # 90 against 95.44 - 5 = 90.44
    assert pusht.verdict == INCONCLUSIVE and pusht.ours == "90.0"
    assert pusht.interval[0] < 90.44 < pusht.interval[1]
    assert "over episodes only (1 training seed)" in pusht.interval_text
    assert c["RWM reaches the paper's SR on cube"].verdict == HOLDS  # 100 [100, 100] >= 95
    assert c["RWM reaches the paper's SR on cube"].interval == (100.0, 100.0)
    assert c["RWM reaches the paper's SR on reacher"].verdict == FAILS  # 50, at most ~75
    lewm = c["RWM is above LeWM"]  # cube 100 vs 80 is clear, the others too
    assert lewm.verdict == HOLDS and lewm.interval[0] > 0
    claims = ledger({"table1": _episodes({**rates, ("cube", "lewm"): 0.9}, n=10)})
    lewm = _by_claim(claims)["RWM is above LeWM"]  # cube 100 vs 90 of 20 episodes
    assert lewm.verdict == INCONCLUSIVE and lewm.interval[0] <= 0 < lewm.interval[1]
    assert "cube +10.0 [" in lewm.interval_text
    n = {v: sum(x.verdict == v for x in claims) for v in (HOLDS, FAILS, INCONCLUSIVE)}
    assert summary(claims) == (f"{n[HOLDS]} of {len(claims)} claims hold, {n[FAILS]} fail, "
                               f"{n[INCONCLUSIVE]} inconclusive, "
                               f"{len(claims) - sum(n.values())} not measured")
    assert n[INCONCLUSIVE] >= 2


def test_verdict_all_and_ties():
    iv = bootstrap.Interval
    assert verdict_all({"a": iv(5, 1, 9), "b": iv(9, 2, 12)}, 0, strict=True) == (
        HOLDS, iv(5, 1, 9))
    assert verdict_all({"a": iv(5, 1, 9), "b": iv(-5, -9, -1)}, 0, strict=True)[0] == FAILS
    assert verdict_all({"a": iv(5, 1, 9), "b": iv(1, -3, 4)}, 0, strict=True) == (
        INCONCLUSIVE, iv(1, -3, 4))
    assert verdict_all({"a": iv(5, 1, 9), "b": bootstrap.NOT_MEASURED}, 0)[0] == NOT_MEASURED
    # a tie at the ceiling shows no ordering: [0, 0] is neither above nor below 0
    assert verdict_all({"a": iv(0, 0, 0)}, 0, strict=True)[0] == INCONCLUSIVE
    assert verdict_all({"a": iv(20, 20, 30)}, 20)[0] == HOLDS  # "at least": the edge holds
    assert Claim("c", "p", "o", HOLDS, "s").interval is None  # old call sites still work


def test_bootstrap_is_deterministic_and_paired():
    d = _episodes({("pusht", "rwm"): 0.6, ("pusht", "lewm"): 0.5}, n=10,
                  seeds={0: 0.0, 1: 0.2, 2: -0.2})
    rwm, lewm = d[d.method == "rwm"], d[d.method == "lewm"]
    a = bootstrap.sr_interval(rwm)
    bootstrap.sr_interval(lewm)  # other draws in between change nothing
    assert bootstrap.sr_interval(rwm) == a  # and in any row order:
    assert bootstrap.sr_interval(rwm.sample(frac=1, random_state=1)) == a
    assert a.mean == pytest.approx(60.0) and a.n_seeds == 3 and a.n_episodes == 60
    assert a.low < 45 and a.high > 75 and not a.episodes_only  # the seeds' spread is in it
    one = bootstrap.sr_interval(rwm[rwm.train_seed == 0])
    assert one.episodes_only and one.n_seeds == 1
    # a difference is paired over the seeds and episodes both share: the same rows give 0
    same = bootstrap.diff_interval(rwm, rwm.assign(method="other"))
    assert (same.mean, same.low, same.high) == (0.0, 0.0, 0.0)
    diff = bootstrap.diff_interval(rwm, lewm)
    assert diff.mean == pytest.approx(10.0) and diff.low < 10 < diff.high
    # each side with its own seeds: drawn independently, still deterministic
    other = lewm.assign(train_seed=lewm.train_seed + 10)
    assert bootstrap.diff_interval(rwm, other) == bootstrap.diff_interval(rwm, other)
    assert not bootstrap.sr_interval(None).measured
    with pytest.raises(ValueError, match="2 envs"):
        bootstrap.sr_interval(pd.concat([rwm, rwm.assign(env="cube")]))


def test_bootstrap_reads_rows_without_the_newer_columns():
    """Rows of older results (no ``episode`` or ``eval_seed`` column) still get an interval."""
    d = _episodes({("pusht", "rwm"): 0.7}, n=10)
    full = bootstrap.sr_interval(d)
    bare = bootstrap.sr_interval(d.drop(columns=["episode"]))
    assert bare == full  # episodes in row order are the same ids here
    assert bootstrap.sr_interval(d.drop(columns=["episode", "eval_seed"])).measured


def test_macro_interval():
    d = _episodes({("pusht", "rwm", "h5"): 0.9, ("cube", "rwm", "h5"): 0.7}, n=10,
                  seeds={0: 0.0, 1: -0.1})
    m = bootstrap.sr_interval(d, macro=True)
    assert m.mean == pytest.approx(75.0) and m.low < 75 < m.high and m.n_seeds == 2
