"""Planners behind one small Protocol, so every method (and an oracle) plugs into one evaluation.

The evaluator calls ``planner.plan(ctx)`` at each replan with a batch of episodes and executes the
returned actions (all of them, or until success or the budget ends) before calling it again.

The context names its episodes (``episode``, ids that an evaluator never reuses in a process) and
the env step of every frame it carries, so a planner may keep per-episode work between replans:
:class:`PathPlanner` encodes each frame and goal once, then reads the latents of the history and
the goal from its cache (a replan encodes one new frame).
"""

from __future__ import annotations

import copy
import itertools
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import torch
import torch.nn.functional as F

from models.rwm import construct, idm_windows


@dataclass
class PlanContext:
    """What a planner may look at, for a batch of N episodes at a replan."""

    pixels: np.ndarray  # (N, H, W, 3) uint8 current observation
    history: np.ndarray  # (N, k-1, H, W, 3) uint8 frames k-1.. model steps back (clamped)
    goal: np.ndarray  # (N, H, W, 3) uint8 goal image
    steps_to_goal: np.ndarray  # (N,) env steps left to the goal's time index (may be <= 0)
    steps_left: np.ndarray  # (N,) env steps left in the budget
    state: np.ndarray  # (N, S) true simulator states (oracles and references only)
    goal_state: np.ndarray  # (N, S)
    probe: np.ndarray  # (N, P) probe states (configuration, no velocities) of the current frame
    probe_history: np.ndarray  # (N, k-1, P) probe states of the history frames
    goal_probe: np.ndarray  # (N, P) probe state of the goal
    action_low: np.ndarray  # (A,)
    action_high: np.ndarray  # (A,)
    noop: np.ndarray  # (A,) the action that holds still
    episode: np.ndarray | None = None
    """(N,) ids of the episodes (:func:`new_episode_ids`: never reused in a process); None when
    the caller names none, and then a planner keeps nothing between calls."""
    step: np.ndarray | None = None  # (N,) env step of the current frame (of ``pixels``/``probe``)
    history_steps: np.ndarray | None = None  # (N, k-1) env step of each history frame


def observations(ctx: PlanContext, source: str) -> tuple[np.ndarray, np.ndarray]:
    """(current, goal) observations of a context for a planner that reads ``source``:
    ``pixels`` (images) or ``probe`` (probe states: a state encoder or an oracle)."""
    if source == "probe":
        return ctx.probe, ctx.goal_probe
    return ctx.pixels, ctx.goal


_episode_ids = itertools.count()


def new_episode_ids(n: int) -> np.ndarray:
    """``n`` episode ids that no earlier call in this process returned (for ``PlanContext.episode``:
    a planner may cache what it computed for an episode under its id)."""
    return np.array([next(_episode_ids) for _ in range(n)], np.int64)


class Planner(Protocol):
    name: str
    frame_skip: int
    history: int

    def plan(self, ctx: PlanContext) -> np.ndarray:
        """Actions to execute before the next replan: (N, T, A) raw env actions."""
        ...


class RandomPlanner:
    """Reference row: uniform random actions, one model step at a time."""

    name = "random"
    source = "none"  # reads no observation

    def __init__(self, seed: int = 0, frame_skip: int = 5, history: int = 1):
        self.rng = np.random.default_rng(seed)
        self.frame_skip, self.history = frame_skip, history

    def plan(self, ctx: PlanContext) -> np.ndarray:
        n, a = len(ctx.steps_left), len(ctx.action_low)
        return self.rng.uniform(ctx.action_low, ctx.action_high,
                                (n, self.frame_skip, a)).astype(np.float32)


class NoopPlanner:
    """Reference row: the action that holds still."""

    name = "noop"
    source = "none"  # reads no observation

    def __init__(self, frame_skip: int = 5, history: int = 1):
        self.frame_skip, self.history = frame_skip, history

    def plan(self, ctx: PlanContext) -> np.ndarray:
        return np.broadcast_to(ctx.noop, (len(ctx.steps_left), self.frame_skip,
                                          len(ctx.noop))).astype(np.float32).copy()


def path_horizon(steps_to_goal: np.ndarray, frame_skip: int, fixed: int = 0,
                 h: int = 1) -> np.ndarray:
    """H per episode: the paper's shrinking horizon ceil(remaining / frame_skip), or a fixed H
    when ``fixed`` > 0; never shorter than ceil(h / frame_skip), so that every replan yields the
    h actions that the closed-loop interval executes (after the goal's time index has passed,
    the path to the goal is then h env steps long rather than one model step)."""
    floor = max(1, -(-h // frame_skip))
    if fixed > 0:
        return np.full(len(steps_to_goal), max(fixed, floor), dtype=np.int64)
    return np.maximum(floor, -(-np.asarray(steps_to_goal) // frame_skip)).astype(np.int64)


class PathPlanner:
    """RWM's encode-construct-decode planner: no rollout, no search.

    ``encode(obs (M, ...)) -> (M, D)`` maps observations to latents: images for RWM
    (``source="pixels"``: the current frame, its history frames and the goal image) or probe
    states for the state oracle (``source="probe"``); ``decode(hist (N, H, k, D), nxt (N, H, D))
    -> (N, H, fs, A)`` raw action blocks (the IDM, unstandardised). The path to the goal has H
    model steps; its first ``h`` env steps are executed, then the planner is called again.

    With ``cache`` (the default) and a context that names its episodes, each observation is
    encoded once: the latents of a goal and of every frame are kept under (episode id, env step)
    until a call no longer names that episode, so a replan encodes only its new frames (one per
    episode when the history frames were current frames at earlier replans). The encoder is
    per-sample (GroupNorm, an eval-mode latent norm), so the actions are those of encoding
    everything at every call, to float tolerance (tests/test_planner_cache.py).
    """

    name = "rwm"
    GOAL = -1
    """The cache's step key of an episode's goal (env steps are >= 0)."""

    def __init__(self, encode: Callable, decode: Callable, *, frame_skip: int, history: int,
                 h: int = 5, horizon: int = 0, source: str = "pixels", cache: bool = True):
        if source not in ("pixels", "probe"):
            raise ValueError(f"source must be pixels or probe, not {source!r}")
        self.encode, self.decode, self.source = encode, decode, source
        self.frame_skip, self.history, self.h, self.horizon = frame_skip, history, h, horizon
        self.cache = cache
        self._latent: dict[tuple[int, int], torch.Tensor] = {}  # (episode, step) -> (D,)
        self._episodes: set[int] = set()

    def _observations(self, ctx: PlanContext):
        if self.source == "probe":
            return ctx.probe, ctx.probe_history, ctx.goal_probe
        return ctx.pixels, ctx.history, ctx.goal

    def _latents(self, ctx: PlanContext):
        """(z_t (N, D), z_h (N, k-1, D), z_g (N, D)) of the context."""
        cur, history, goal = self._observations(ctx)
        n, k = len(cur), self.history
        if not self.cache or ctx.episode is None or ctx.step is None \
                or ctx.history_steps is None:  # everything, in one encoder call
            z = self.encode(np.concatenate([cur, goal, history.reshape(-1, *cur.shape[1:])]))
            return z[:n], z[2 * n:].reshape(n, k - 1, z.shape[-1]), z[n:2 * n]
        eps = ctx.episode.tolist()
        if not self._episodes.issuperset(eps) or len(self._episodes) > len(eps):
            live = set(eps)  # a new batch, or finished episodes: forget the others
            self._latent = {key: z for key, z in self._latent.items() if key[0] in live}
            self._episodes = live
        steps = np.asarray(ctx.step).tolist()
        hsteps = np.asarray(ctx.history_steps).tolist()  # (N, k-1)
        keys = [(e, s) for e, s in zip(eps, steps)] + [(e, self.GOAL) for e in eps] + \
               [(e, s) for e, row in zip(eps, hsteps) for s in row]
        cache = self._latent
        missing: dict[tuple[int, int], int] = {}  # key -> its index in keys
        for i, key in enumerate(keys):
            if key not in cache and key not in missing:
                missing[key] = i
        if missing:
            obs = []
            for i in missing.values():
                if i < n:
                    obs.append(cur[i])
                elif i < 2 * n:
                    obs.append(goal[i - n])
                else:
                    j, m = divmod(i - 2 * n, k - 1)
                    obs.append(history[j, m])
            z_new = self.encode(np.stack(obs))
            for key, z in zip(missing, z_new):
                cache[key] = z
        z = torch.stack([cache[key] for key in keys])  # (N + N + N(k-1), D)
        return z[:n], z[2 * n:].reshape(n, k - 1, z.shape[-1]), z[n:2 * n]

    def plan(self, ctx: PlanContext) -> np.ndarray:
        with torch.inference_mode():
            return self._plan(ctx)

    def _plan(self, ctx: PlanContext) -> np.ndarray:
        k = self.history
        z_t, z_h, z_g = self._latents(ctx)  # (N, D), (N, k-1, D), (N, D)
        H = path_horizon(ctx.steps_to_goal, self.frame_skip, self.horizon, self.h)
        # episodes of a batch usually share H: one IDM call per distinct H
        groups = [slice(None)] if (H == H[0]).all() else \
            [np.flatnonzero(H == v) for v in np.unique(H)]
        parts = []
        for sel in groups:
            path = construct(z_t[sel], z_g[sel], int(H[sel][0]))  # (n, H+1, D)
            hist, nxt = idm_windows(torch.cat([z_h[sel], path], 1), k)  # (n, H, k, D), (n, H, D)
            blocks = self.decode(hist, nxt)  # (n, H, fs, A)
            acts = np.asarray(blocks, np.float32).reshape(len(blocks), -1, blocks.shape[-1])
            parts.append((sel, acts[:, :self.h]))
        m = min(a.shape[1] for _, a in parts)  # every episode gets the same number of actions
        if len(parts) == 1:
            out = parts[0][1]
        else:
            out = np.empty((len(H), m, parts[0][1].shape[-1]), np.float32)
            for sel, a in parts:
                out[sel] = a[:, :m]
        return np.clip(out, ctx.action_low, ctx.action_high)


def reference_planner(name: str, *, frame_skip: int, seed: int = 0):
    """A reference row's planner (``models.methods.REFERENCES``); ``seed`` is the eval seed."""
    if name == "random":
        return RandomPlanner(seed=seed, frame_skip=frame_skip)
    if name == "noop":
        return NoopPlanner(frame_skip=frame_skip)
    raise ValueError(f"unknown reference {name!r}; choose from random, noop")


def rwm_planner(module, plan, *, seed: int = 0, device: str | torch.device = "cpu"
                ) -> PathPlanner:
    """The PathPlanner of a trained RWM module with ``plan.h`` and ``plan.horizon`` (the
    planner is deterministic: ``seed`` is not used)."""
    module = module.to(device).eval()
    if module.reads_state:  # the state encoder: probe states in, nothing to convert
        encoder = module.encoder

        def encode(states):
            return encoder(torch.from_numpy(np.asarray(states, np.float32)).to(device)).float()
    else:
        encoder = planning_encoder(module.encoder, device)

        def encode(pixels):
            return encoder(torch.from_numpy(np.ascontiguousarray(pixels)).to(device)).float()

    def decode(hist, nxt):
        blocks = module.idm(hist, nxt)  # (N, H, fs*A) standardised
        return module.unstandardise_blocks(blocks).cpu().numpy()

    m = module.mcfg
    return PathPlanner(encode, decode, frame_skip=m.frame_skip, history=m.history, h=plan.h,
                       horizon=plan.horizon, source="probe" if module.reads_state else "pixels")


class PatchConv2d(torch.nn.Module):
    """A ``Conv2d`` that computes a small output as one matrix product over its input's patches.

    The patches of a channels-last input are a strided view of the padded input, copied once into
    a (positions, kh * kw * C) matrix. With at most ``MAX_ROWS`` output positions in the batch
    this beats the convolution call on a CPU thread, whose fixed cost dominates on small maps
    (the quick CNN on one 64 px frame, one thread: its layers on 32 to 8 px maps took 0.20 ms
    as matrix products and 0.30 ms as convolutions, on a shared 2-core machine); larger outputs
    go to the convolution. Same numbers to float tolerance."""

    MAX_ROWS = 256

    def __init__(self, conv: torch.nn.Conv2d):
        super().__init__()
        self.conv = conv
        kh, kw = conv.kernel_size
        self.register_buffer("weight_t", conv.weight.detach().permute(2, 3, 1, 0)
                             .reshape(kh * kw * conv.in_channels, conv.out_channels).contiguous())

    @staticmethod
    def fits(conv: torch.nn.Module) -> bool:
        return (isinstance(conv, torch.nn.Conv2d) and conv.groups == 1
                and tuple(conv.dilation) == (1, 1) and conv.padding_mode == "zeros"
                and not isinstance(conv.padding, str))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        c = self.conv
        n, ch, h, w = x.shape
        (kh, kw), (sh, sw), (ph, pw) = c.kernel_size, c.stride, c.padding
        ho, wo = (h + 2 * ph - kh) // sh + 1, (w + 2 * pw - kw) // sw + 1
        if n * ho * wo > self.MAX_ROWS:
            return c(x)
        xp = F.pad(x.permute(0, 2, 3, 1), (0, 0, pw, pw, ph, ph))  # (n, H + 2p, W + 2p, C)
        s = xp.stride()
        patches = xp.as_strided((n, ho, wo, kh, kw, ch),
                                (s[0], sh * s[1], sw * s[2], s[1], s[2], s[3]))
        cols = patches.reshape(n * ho * wo, kh * kw * ch)
        y = cols @ self.weight_t if c.bias is None else torch.addmm(c.bias, cols, self.weight_t)
        return y.view(n, ho, wo, -1).permute(0, 3, 1, 2)  # channels-last again


def planning_encoder(encoder: torch.nn.Module, device: str | torch.device = "cpu"
                     ) -> torch.nn.Module:
    """A copy of an image encoder for planning: eval mode, weights in the channels-last layout
    and, on the CPU, its convolutions as :class:`PatchConv2d`. Frames arrive as uint8
    (N, H, W, 3), which the encoder permutes to (N, 3, H, W) without a copy, so the input is
    channels-last already; with weights in the same layout oneDNN runs each convolution without
    converting it (one 64 px frame, quick CNN, one thread: 0.8 -> 0.6 ms on a shared 2-core
    machine). The numbers are those of ``encoder``, to float tolerance."""
    enc = copy.deepcopy(encoder).eval().to(device).to(memory_format=torch.channels_last)
    if torch.device(device).type == "cpu":
        for mod in list(enc.modules()):
            for child, sub in list(mod.named_children()):
                if PatchConv2d.fits(sub):
                    setattr(mod, child, PatchConv2d(sub))
    return enc
