"""The claims ledger: verdicts from hand-made result tables."""

import numpy as np
import pandas as pd

from reports.claims import FAILS, HOLDS, NOT_MEASURED, ledger, summary


def _episodes(rates: dict[tuple, float], extra: dict | None = None, n: int = 20) -> pd.DataFrame:
    """Episode rows with the given success rate per (env, method[, tag]) key, 2 eval seeds."""
    rows = []
    for key, sr in rates.items():
        env, method = key[0], key[1]
        for es in (0, 1):
            k = int(round(sr * n))
            for i in range(n):
                row = dict(env=env, method=method, train_seed=0, eval_seed=es, episode=i,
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
    rates = {("pusht", "rwm"): 0.95, ("cube", "rwm"): 0.6, ("reacher", "rwm"): 1.0,
             ("tworoom", "rwm"): 1.0}
    for e in ("pusht", "cube", "reacher", "tworoom"):
        rates[(e, "lewm")] = 0.5
        rates[(e, "gcidm")] = 0.7
    rates[("tworoom", "gcidm")] = 1.0  # not below RWM there: the GC-IDM ordering fails
    c = _by_claim(ledger({"table1": _episodes(rates)}))
    assert c["RWM reaches the paper's SR on pusht"].verdict == HOLDS  # 95 >= 95.44 - 5
    assert c["RWM reaches the paper's SR on cube"].verdict == FAILS  # 60 < 100 - 5
    assert c["RWM is above LeWM"].verdict == HOLDS  # cube 60 > 50 and the others
    assert c["RWM is above GC-IDM on Cube, Reacher and TwoRoom"].verdict == FAILS
    assert c["RWM's plan is far cheaper than LeWM's CEM"].verdict == HOLDS  # 50x
    assert "50x" in c["RWM's plan is far cheaper than LeWM's CEM"].ours


def test_table3_and_closeloop_claims():
    # the oracle's rows beside RWM's (Table 3 trains both per loss set) must not count
    t3 = _episodes({("pusht", "rwm", "int"): 0.9, ("pusht", "rwm", "int+enc"): 0.9,
                    ("pusht", "rwm", "int+consist"): 0.65, ("pusht", "rwm", "all"): 0.9,
                    ("pusht", "rwm", "enc+consist"): 0.5, ("pusht", "oracle", "int"): 0.1,
                    ("pusht", "oracle", "enc+consist"): 0.9})
    cl = _episodes({("pusht", "rwm", "h5"): 0.9, ("pusht", "rwm", "h25"): 0.6,
                    ("cube", "rwm", "h5"): 0.8, ("cube", "rwm", "h25"): 0.8})
    c = _by_claim(ledger({"table3": t3, "closeloop": cl}))
    t3c = c["Every loss set with L_int is at least 20 points above enc+consist on PushT"]
    assert t3c.verdict == FAILS and "smallest gap 15.0" in t3c.ours  # int+consist: 65 - 50
    assert c["Macro SR falls from h=5 to h=25"].verdict == HOLDS  # 85 > 70
    assert "h=5 85.0, h=25 70.0" in c["Macro SR falls from h=5 to h=25"].ours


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
