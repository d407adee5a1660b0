"""The stages as plain functions of a frozen config: each returns its artifact's folder, skipping
work that is already complete. The CLI, the experiments and the sweeps all call these."""

from __future__ import annotations

from pathlib import Path

from harness.config import Config, to_dict
from harness.progress import Bar
from harness.runs import dataset_dir


def ensure_dataset(cfg: Config, runs: Path, *, quiet: bool = False) -> Path:
    """Collect the dataset of ``cfg`` unless a complete one exists; return its folder."""
    from envs.collect import collect
    from envs.dataset import MANIFEST

    out = dataset_dir(cfg, runs)
    if (out / MANIFEST).exists():
        return out
    d = cfg.data
    n_shards = -(-d.episodes // d.episodes_per_shard)
    with Bar(f"collect {cfg.env}", n_shards) as bar:
        collect(
            cfg.env, out, episodes=d.episodes, episode_steps=d.episode_steps,
            resolution=d.resolution, seed=d.seed, workers=d.workers,
            episodes_per_shard=d.episodes_per_shard, policy_scale=d.policy_scale,
            config={"env": cfg.env, "data": to_dict(d)},
            progress=lambda done, total: bar.update(done, total, info="shards"),
        )
    return out


def load_dataset(cfg: Config, runs: Path, verify: bool = True):
    """Collect if needed, then open the memory-mapped dataset."""
    from envs import ENVS
    from envs.dataset import TrajectoryDataset

    return TrajectoryDataset(ensure_dataset(cfg, runs), env_id=ENVS[cfg.env], verify=verify)
