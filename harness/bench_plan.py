"""Planning latency of RWM, LeWM (CEM) and GC-IDM, measured in one run on one encoder size.

Latency does not depend on the weights, so the modules are built untrained from the preset's
config (no dataset, no training) and fed PlanContexts of random images. For each method and for
a batch of 1 episode and of ``episodes_batch`` episodes this measures the wall time of one
``planner.plan(ctx)`` call (the median over at least ``repeats`` calls after a warm-up call; a
fast planner gets more calls, about TIMED_S seconds of them, so that a busy machine's hiccups do
not decide its median) and divides it
by the env steps that call's plan executes (the length of the returned action sequence: RWM
``plan.h``, LeWM ``cem_receding * frame_skip``, GC-IDM 1). Ratios are against RWM at the same
batch size, measured in the same process.

The calls are the successive replans of one batch of episodes, as the evaluator makes them: the
warm-up call is the episodes' first replan (env step 0) and each timed call the next one
(``plan.h`` env steps later), with one new frame per episode, the same goal, and the history
frames the evaluator would pass (frames of earlier steps). The path length stays that of the
first replan (the longest). A planner that keeps per-episode latents (RWM) therefore encodes one
frame per episode per timed call; the row "episode start" times RWM's first replan, where every
frame and the goal are new.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch
from rich.console import Console
from rich.table import Table

from envs import make_env
from harness.config import Config, to_dict
from models.planners import PlanContext, new_episode_ids, rwm_planner

console = Console()
if not console.is_terminal:  # piped or captured: rich would wrap the table at 80 columns
    console = Console(width=120)


def _replans(cfg: Config, n: int, history: int, count: int, a_low, a_high, noop, rng,
             probe_dim: int = 1) -> list[PlanContext]:
    """The first ``count`` replans of ``n`` new episodes with random frames (and random probe
    states of ``probe_dim`` values, which a state encoder reads): replan r is at env
    step r * plan.h, with the frames the evaluator stores (replan steps and multiples of
    frame_skip) and passes (the newest stored frame at or before each history step)."""
    res, fs, h = cfg.data.resolution, cfg.model.frame_skip, cfg.plan.h
    ids = new_episode_ids(n)
    frames: dict[int, np.ndarray] = {}  # env step -> (n, H, W, 3)
    probes: dict[int, np.ndarray] = {}  # env step -> (n, probe_dim)

    def frame(step: int) -> np.ndarray:
        if step not in frames:
            frames[step] = rng.integers(0, 256, (n, res, res, 3), dtype=np.uint8)
        return frames[step]

    def probe(step: int) -> np.ndarray:
        if step not in probes:
            probes[step] = rng.standard_normal((n, probe_dim)).astype(np.float32)
        return probes[step]

    goal, out = frame(-1), []
    for r in range(count):
        t = r * h
        stored = sorted({*(r2 * h for r2 in range(r + 1)), *range(0, t + 1, fs)})
        hist = [max(s for s in stored if s <= max(0, t - (history - 1 - m) * fs))
                for m in range(history - 1)]
        out.append(PlanContext(
            pixels=frame(t), goal=goal,
            history=np.stack([frame(s) for s in hist], 1) if hist else
            np.zeros((n, 0, res, res, 3), np.uint8),
            steps_to_goal=np.full(n, cfg.eval.goal_offset), steps_left=np.full(n, cfg.eval.budget),
            state=np.zeros((n, 1), np.float32), goal_state=np.zeros((n, 1), np.float32),
            probe=probe(t), probe_history=(np.stack([probe(s) for s in hist], 1) if hist else
                                           np.zeros((n, 0, probe_dim), np.float32)),
            goal_probe=probe(-1), action_low=a_low, action_high=a_high,
            noop=noop, episode=ids, step=np.full(n, t),
            history_steps=np.tile(np.array(hist, np.int64), (n, 1)),
        ))
    return out


def _planners(cfg: Config, action_dim: int, device: str) -> list[tuple[str, object]]:
    from models.gcidm import GCIDMModule, gcidm_planner
    from models.lewm import LeWMModule, cem_planner
    from models.lit import RWMModule
    from models.methods import encoder_inputs

    kw = dict(model=to_dict(cfg.model), train=to_dict(cfg.train),
              resolution=cfg.data.resolution, action_dim=action_dim, total_steps=1)
    torch.manual_seed(0)
    rwm = RWMModule(**kw, rwm=to_dict(cfg.rwm), **encoder_inputs("rwm", cfg.model, cfg.env))
    lewm = LeWMModule(**kw, lewm=to_dict(cfg.lewm), **encoder_inputs("lewm", cfg.model, cfg.env))
    gcidm = GCIDMModule(**kw, gcidm=to_dict(cfg.gcidm), lewm_hparams=dict(lewm.hparams),
                        **encoder_inputs("gcidm", cfg.model, cfg.env))
    p = cfg.plan
    return [
        (f"RWM h={p.h}", rwm_planner(rwm, p, device=device)),
        (f"LeWM CEM {p.cem_samples}x{p.cem_iters}", cem_planner(lewm, p, seed=0, device=device)),
        ("GC-IDM", gcidm_planner(gcidm, p, device=device)),
    ]


TIMED_S = 0.5
"""Seconds of timed calls a fast planner gets (at most MAX_CALLS calls)."""
MAX_CALLS = 400


def _calls(planner, ctx: PlanContext, repeats: int) -> int:
    """How many timed calls: ``repeats``, or more when one call (timed here once) is fast."""
    t0 = time.perf_counter()
    planner.plan(ctx)
    once = time.perf_counter() - t0
    return int(min(MAX_CALLS, max(repeats, TIMED_S // max(once, 1e-6))))


def _time(planner, contexts: list[PlanContext], device: str) -> tuple[float, float, int]:
    """(median wall seconds per plan call, median process CPU seconds per call, env steps the
    plan executes) over ``contexts[1:]``, after a warm-up call on ``contexts[0]``. CPU time is
    the robust figure on a shared machine with one torch thread; wall time is the latency."""
    sync = torch.cuda.synchronize if device.startswith("cuda") else (lambda: None)
    steps = int(np.asarray(planner.plan(contexts[0])).shape[1])  # warm-up
    wall, cpu = [], []
    for ctx in contexts[1:]:
        sync()
        t0, c0 = time.perf_counter(), time.process_time()
        planner.plan(ctx)
        sync()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return float(np.median(wall)), float(np.median(cpu)), steps


def bench_plan(cfg: Config, episodes_batch: int = 10, repeats: int = 5,
               runs: Path | None = None, *, device: str = "cpu", threads: int = 0) -> list[dict]:
    """Measure and print latency per replan and per executed env step of the modules of
    ``cfg``'s size; return the rows. ``threads`` > 0 sets torch's thread count; with ``runs``
    the rows are also written to ``runs/bench/plan-<env>-<preset>.json``.
    """
    if threads > 0:
        torch.set_num_threads(threads)
    e = make_env(cfg.env, resolution=cfg.data.resolution)
    a_low, a_high = e.action_space.low, e.action_space.high
    noop, action_dim = e.noop_action(), int(np.prod(e.action_space.shape))
    e.close()
    from envs import env_spec

    probe_dim = int(env_spec(cfg.env).probe_state_dim)
    planners = _planners(cfg, action_dim, device)
    rwm_label, rwm = planners[0]
    planners.insert(1, (f"{rwm_label}, episode start", rwm))
    rng = np.random.default_rng(0)
    rows: list[dict] = []
    for n in sorted({1, max(1, episodes_batch)}):
        base = None
        for label, planner in planners:
            calls = _calls(planner, _replans(cfg, n, planner.history, 1, a_low, a_high, noop,
                                             rng, probe_dim)[0], max(1, repeats))
            if label.endswith("episode start"):  # new episodes at every call: nothing cached
                ctxs = [_replans(cfg, n, planner.history, 1, a_low, a_high, noop, rng, probe_dim)[0]
                        for _ in range(calls + 1)]
            else:
                ctxs = _replans(cfg, n, planner.history, calls + 1, a_low, a_high, noop, rng,
                                probe_dim)
            sec, cpu, steps = _time(planner, ctxs, device)
            per_step = sec / steps
            if base is None:
                base = (sec, per_step)
            rows.append({"method": label, "batch": n, "calls": calls, "replan_ms": 1e3 * sec,
                         "replan_cpu_ms": 1e3 * cpu,
                         "env_steps_per_replan": steps, "ms_per_env_step": 1e3 * per_step,
                         "replan_x_rwm": sec / base[0], "env_step_x_rwm": per_step / base[1],
                         # planning-only episodes/s: a budget of env steps per episode
                         "episodes_per_s": n / (per_step * cfg.eval.budget)})
    m, p = cfg.model, cfg.plan
    title = (f"planning latency, {cfg.env} {cfg.preset}: {m.encoder} {cfg.data.resolution} px, "
             f"latent {m.latent_dim}, CEM {p.cem_samples}x{p.cem_iters} top {p.cem_topk} "
             f"horizon {p.cem_horizon}, {device}, {torch.get_num_threads()} threads, median of "
             f"the calls")
    t = Table(title=title)
    t.add_column("method", no_wrap=True)
    for c in ("episodes", "calls", "ms/replan", "cpu ms/replan", "steps/replan", "ms/env step",
              "replan/RWM", "step/RWM", "episodes/s"):
        t.add_column(c, justify="right")
    for r in rows:
        t.add_row(r["method"], str(r["batch"]), str(r["calls"]), f"{r['replan_ms']:.2f}",
                  f"{r['replan_cpu_ms']:.2f}",
                  str(r["env_steps_per_replan"]), f"{r['ms_per_env_step']:.3f}",
                  f"{r['replan_x_rwm']:.1f}x", f"{r['env_step_x_rwm']:.1f}x",
                  f"{r['episodes_per_s']:.2f}")
    console.print(t)
    console.print("Each timed call is the next replan of the same episodes (one new frame per "
                  "episode; RWM keeps the latents of earlier frames and the goal); RWM's "
                  "episode start = its first replan, every frame new. ms/env step = ms/replan / "
                  "env steps the replan executes (for the whole batch of episodes); episodes/s = "
                  "planning only, budget env steps per episode; ratios (of wall time) against "
                  "RWM at the same batch size; cpu ms = process CPU time (all threads), the "
                  "robust figure on a busy machine; calls = timed calls (at least --repeats, "
                  f"about {TIMED_S:g} s of them for a fast planner).")
    if runs is not None:
        from envs.files import write_json

        out = Path(runs) / "bench" / f"plan-{cfg.env}-{cfg.preset}.json"
        out.parent.mkdir(parents=True, exist_ok=True)
        write_json(out, {"config": to_dict(cfg), "device": device,
                         "threads": torch.get_num_threads(), "repeats": repeats, "rows": rows})
    return rows
