"""Planning and the evaluation protocol: an oracle loop, start rows, success at any step,
aggregation, and the table runner's skip/resume behaviour."""

import numpy as np
import pandas as pd
import pytest
import torch

from harness.config import make_config
from harness.evaluate import run_episodes, sample_starts
from models.planners import PathPlanner, path_horizon

SPEED = 5.0  # TwoRoom px per env step at |action| = 1
FS, K = 5, 3


def oracle_planner(h=5):
    """Oracle encoder (the true agent position is the latent) and oracle inverse model (the
    action block that moves the agent from one latent to the next in FS steps)."""

    def encode(probe_states):  # TwoRoom's probe state is the agent position
        return torch.as_tensor(np.asarray(probe_states)[:, :2], dtype=torch.float32)

    def decode(hist, nxt):
        step = (nxt - hist[..., -1, :]) / (FS * SPEED)  # (N, H, 2) per env step
        return step[:, :, None, :].expand(-1, -1, FS, -1).numpy()

    return PathPlanner(encode, decode, frame_skip=FS, history=K, h=h, source="probe")


def test_path_horizon_shrinks():
    assert path_horizon(np.array([25, 20, 3, 0, -10]), 5).tolist() == [5, 4, 1, 1, 1]
    assert path_horizon(np.array([25, 0]), 5, fixed=5).tolist() == [5, 5]
    # the closed-loop interval h: each replan yields at least h actions
    assert path_horizon(np.array([25, 10, 0]), 5, h=25).tolist() == [5, 5, 5]
    assert path_horizon(np.array([25, 10, 0]), 5, h=10).tolist() == [5, 2, 2]


def test_oracle_planner_reaches_tworoom_goals():
    rng = np.random.default_rng(0)
    starts = np.stack([rng.uniform([20, 20], [90, 200]) for _ in range(8)])  # left room
    goals = starts + rng.uniform(-40, 40, starts.shape)
    goals = np.clip(goals, 20, [95, 200])
    res = run_episodes("tworoom", oracle_planner(), starts, goals, resolution=32, budget=50,
                       goal_offset=25, num_envs=4)
    assert all(r.success for r in res)
    assert all(0 < r.steps_to_success <= 50 for r in res)


class PassThrough:
    """Walks onto the goal, then walks away: success must still count (any step)."""

    name, frame_skip, history = "pass", 5, 1

    def plan(self, ctx):
        d = (ctx.goal_state[:, :2] - ctx.state[:, :2]) / SPEED
        steps = int(np.ceil(np.abs(d).max()))
        toward = np.repeat((d / max(steps, 1))[:, None], max(steps, 1), 1)
        away = np.repeat(np.array([[[1.0, 0.0]]]), 20, 1).repeat(len(d), 0)
        return np.concatenate([toward, away], 1).astype(np.float32)


def test_success_counts_at_any_step():
    starts, goals = np.array([[30.0, 150.0]]), np.array([[60.0, 150.0]])
    res = run_episodes("tworoom", PassThrough(), starts, goals, resolution=32, budget=50,
                       goal_offset=25, num_envs=1)
    # reached inside a chunk that then walks away: the episode stops there, counted as success
    assert res[0].success
    assert res[0].steps_to_success == 3


def test_start_rows_respect_the_offset(smoke_cfg, smoke_dataset):
    cfg = smoke_cfg("tworoom", "eval.episodes=50")
    ds = smoke_dataset("tworoom")
    rows = sample_starts(ds, cfg.eval, eval_seed=0)
    assert len(rows) == 50
    assert np.all(rows + cfg.eval.goal_offset <= ds.ep_last[rows])
    assert np.all(ds.episode[rows] == ds.episode[rows + cfg.eval.goal_offset])
    assert not np.array_equal(rows, sample_starts(ds, cfg.eval, eval_seed=1))
    _, val = ds.episode_split(0.5)
    held = sample_starts(ds, cfg.eval, 0, episodes=val)
    assert np.isin(ds.episode[held], val).all()


def test_aggregation_on_a_hand_made_table():
    from reports.aggregate import sr_table

    rows = []
    # env a: seed 0 -> eval seeds 50%, 100% -> 75; seed 1 -> 25%, 75% -> 50
    for seed, per_eval in ((0, (0.5, 1.0)), (1, (0.25, 0.75))):
        for es, sr in zip((0, 1), per_eval):
            for ep in range(4):
                rows.append(dict(env="a", method="m", train_seed=seed, eval_seed=es,
                                 success=ep < sr * 4, hard=ep % 2 == 0))
    # env b: always 100%
    for seed in (0, 1):
        for es in (0, 1):
            rows += [dict(env="b", method="m", train_seed=seed, eval_seed=es, success=True,
                          hard=True)] * 4
    t = sr_table(pd.DataFrame(rows)).set_index("env")
    assert t.loc["a", "mean"] == pytest.approx(62.5)
    assert t.loc["a", "std"] == pytest.approx(np.std([75, 50], ddof=1))
    assert t.loc["b", "mean"] == pytest.approx(100)
    # macro per seed: (75+100)/2, (50+100)/2
    assert t.loc["macro", "mean"] == pytest.approx(81.25)
    assert t.loc["macro", "std"] == pytest.approx(np.std([87.5, 75], ddof=1))


def test_table1_skips_finished_cells_and_resumes(tmp_path):
    from envs.files import read_json
    from harness.experiments import plan, run
    from harness.runs import eval_dir, model_dir

    p = plan("table1", preset="smoke", runs=tmp_path, envs=["tworoom"], methods=["rwm"])
    out = run(p, tmp_path, workers=2)
    df = pd.read_parquet(out / "episodes.parquet")
    assert set(df.method) == {"rwm", "random", "noop"}
    meta = read_json(out / "meta.json")
    assert meta["failures"] == {} and set(meta["cells"]) == {
        "tworoom-rwm-s0", "tworoom-random-s0", "tworoom-noop-s0"}
    cfg = make_config("smoke", "tworoom")
    ev, md = eval_dir(cfg, "rwm", 0, tmp_path), model_dir(cfg, "rwm", 0, tmp_path)
    stamp = (ev / "episodes.parquet").stat().st_mtime
    # a second run does no work
    df2 = pd.read_parquet(run(p, tmp_path, workers=2) / "episodes.parquet")
    assert (ev / "episodes.parquet").stat().st_mtime == stamp
    pd.testing.assert_frame_equal(df.reset_index(drop=True), df2.reset_index(drop=True))
    # simulate a kill during training (checkpoint kept, no final model) and during eval
    (md / "model.ckpt").unlink()
    (md / "status.json").unlink()
    (md / "summary.json").unlink()
    for q in ev.glob("*.parquet"):
        q.unlink()
    (ev / "status.json").unlink()
    df3 = pd.read_parquet(run(p, tmp_path, workers=2) / "episodes.parquet")
    assert read_json(md / "status.json")["state"] == "done"
    assert read_json(md / "summary.json")["steps"] == cfg.train.max_steps
    assert len(df3) == len(df)
    assert (ev / "episodes.parquet").exists()


def test_evaluation_never_collects_or_trains(tmp_path, smoke_cfg):
    from harness.stages import MissingInput, collect, evaluate

    cfg = smoke_cfg("tworoom")
    with pytest.raises(MissingInput, match="no dataset"):
        evaluate(cfg, "rwm", 0, tmp_path)
    collect(cfg, tmp_path)
    with pytest.raises(MissingInput, match="no trained rwm model"):
        evaluate(cfg, "rwm", 0, tmp_path)
    assert not (tmp_path / "models").exists()


def test_heldout_start_split_uses_episodes_kept_out_of_training(smoke_runs, smoke_cfg,
                                                               smoke_dataset):
    """The evaluation stage itself draws its start rows from the held-out episodes only: with
    ``start_split=all`` the same draw reaches other episodes, so ignoring the setting fails."""
    from harness.config import ConfigError
    from harness.scheduler import build
    from models.data import SegmentDataModule

    with pytest.raises(ConfigError, match="heldout_frac"):
        smoke_cfg("tworoom", "eval.start_split=heldout")
    over = ("train.heldout_frac=0.25", "eval.episodes=20")
    ds = smoke_dataset("tworoom")
    cfg = smoke_cfg("tworoom", *over, "eval.start_split=heldout")
    dm = SegmentDataModule(ds, frame_skip=5, segment=3, history=3, batch_size=8,
                           heldout_frac=cfg.train.heldout_frac)
    trained = set(ds.episode[dm.train_anchors]) | set(ds.episode[dm.val_anchors])
    held = set(dm.heldout_episodes)
    assert held and not (held & trained)
    starts = {}
    for split in ("heldout", "all"):
        c = smoke_cfg("tworoom", *over, f"eval.start_split={split}")
        out = build(c, "rwm", 0, smoke_runs, "eval")
        starts[split] = pd.read_parquet(out / "episodes.parquet").start_row.to_numpy()
    assert set(ds.episode[starts["heldout"]]) <= held
    assert set(ds.episode[starts["all"]]) - held  # the default split does reach other episodes


def test_stage_lock_is_exclusive_and_says_it_waits(tmp_path):
    import threading
    import time

    from harness.runs import artifact_lock

    folder = tmp_path / "models" / "x"
    order, messages = [], []

    def second():
        with artifact_lock(folder, on_wait=messages.append):
            order.append("second")

    with artifact_lock(folder):
        t = threading.Thread(target=second)
        t.start()
        time.sleep(0.3)
        order.append("first")
    t.join(5)
    assert order == ["first", "second"]
    assert messages and "waiting for" in messages[0] and str(folder) in messages[0]


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_evaluation_and_probes_run_on_the_training_device(tmp_path, smoke_cfg):
    """On a GPU machine the model trains on the GPU, and its evaluation and probes run there
    too; every row records the device that ran it (``pytest -m gpu``)."""
    from envs.files import read_json
    from harness.scheduler import build

    cfg = smoke_cfg("tworoom")
    run = build(cfg, "rwm", 0, tmp_path, "train")
    assert read_json(run / "summary.json")["device_type"] == "cuda"
    for final, rows in (("eval", "episodes.parquet"), ("probe", "probes.parquet")):
        df = pd.read_parquet(build(cfg, "rwm", 0, tmp_path, final) / rows)
        assert df.device.str.startswith("cuda").all(), (final, df.device.iloc[0])


def test_planning_time_is_the_planners_share_of_the_episode():
    """``plan_s`` is the time inside ``planner.plan`` per episode: part of its wall time, and it
    grows with a slow planner while the rest of the episode does not."""
    import time

    class Slow(PassThrough):
        def plan(self, ctx):
            time.sleep(0.05)
            return super().plan(ctx)

    starts, goals = np.array([[30.0, 150.0]] * 2), np.array([[60.0, 150.0]] * 2)
    fast = run_episodes("tworoom", PassThrough(), starts, goals, resolution=32, budget=50,
                        goal_offset=25, num_envs=2)
    slow = run_episodes("tworoom", Slow(), starts, goals, resolution=32, budget=50,
                        goal_offset=25, num_envs=2)
    assert all(0 <= r.plan_s <= r.wall_s for r in fast + slow)
    # one replan for a batch of 2: each episode's share is half the sleep
    assert all(r.plan_s >= 0.025 for r in slow) and all(r.plan_s < 0.025 for r in fast)


def test_an_evaluation_builds_its_envs_once_for_all_eval_seeds(smoke_runs, smoke_cfg,
                                                              smoke_dataset, monkeypatch):
    """Cube's env costs about 2 s to build: an evaluation builds its ``num_envs`` once and
    resets them for every eval seed, with the episodes of envs built afresh for each seed."""
    import harness.evaluate as evaluate_mod
    from harness.stages import evaluate, open_dataset
    from models.planners import reference_planner

    cfg = smoke_cfg("tworoom", "eval.eval_seeds=0,1,2", "eval.episodes=5", "eval.num_envs=2")
    smoke_dataset("tworoom")
    builds = []
    real = evaluate_mod.make_env
    monkeypatch.setattr(evaluate_mod, "make_env", lambda *a, **k: builds.append(1) or real(*a, **k))
    out = evaluate(cfg, "random", 0, smoke_runs)
    drawn = (out / "failures.png").exists()  # the typical failures, drawn by one env of its own
    assert len(builds) == cfg.eval.num_envs + drawn  # not one set per eval seed
    df = pd.read_parquet(out / "episodes.parquet")
    ds = open_dataset(cfg, smoke_runs, verify=False)
    for es in cfg.eval.eval_seeds:  # the same episodes as with fresh envs per seed
        starts = sample_starts(ds, cfg.eval, es)
        fresh = run_episodes(cfg.env, reference_planner("random", frame_skip=5, seed=es),
                             ds.state[starts], ds.state[starts + cfg.eval.goal_offset],
                             resolution=ds.resolution, budget=cfg.eval.budget,
                             goal_offset=cfg.eval.goal_offset, num_envs=cfg.eval.num_envs,
                             env_kwargs=ds.env_kwargs)
        part = df[df.eval_seed == es]
        assert part.final_distance.tolist() == pytest.approx([r.final_distance for r in fresh])
        assert part.success.tolist() == [r.success for r in fresh]
