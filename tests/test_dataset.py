"""Dataset: round trip, determinism, frame-skip blocks, corruption detection, interruption."""

import json

import numpy as np
import pytest

from envs.collect import collect
from envs.config import DataConfig
from envs.dataset import MANIFEST, DatasetError, SegmentView, TrajectoryDataset

EPISODES, STEPS, RES = 4, 30, 32


def _collect(path, workers=1, seed=0):
    data = DataConfig(policy="expert", episodes=EPISODES, episode_steps=STEPS, resolution=RES,
                      seed=seed, workers=workers, episodes_per_shard=2)
    return collect("tworoom", data, path)


@pytest.fixture(scope="module")
def ds_path(tmp_path_factory):
    return _collect(tmp_path_factory.mktemp("ds") / "tworoom")


def test_round_trip(ds_path):
    ds = TrajectoryDataset(ds_path, env_id="rwm/TwoRoom-v0")
    assert len(ds) == EPISODES * (STEPS + 1)
    assert ds.pixels(np.arange(3)).shape == (3, RES, RES, 3)
    assert ds.pixels(np.arange(3)).dtype == np.uint8
    assert list(ds.episodes) == list(range(EPISODES))
    assert ds.last.sum() == EPISODES
    m = json.loads((ds_path / MANIFEST).read_text())
    assert m["rows"] == len(ds) and m["env_steps"] == EPISODES * STEPS
    assert m["policy"] == "tworoom_noisy_expert" and m["config"]["data"]["policy"] == "expert"
    # re-rendering a stored state reproduces the stored image
    from envs import make_env

    env = make_env("tworoom", resolution=RES)
    env.set_state(ds.state[7])
    assert np.array_equal(env.render(), ds.pixels([7])[0])


def test_pixels_are_memory_mapped(ds_path):
    import pyarrow as pa

    before = pa.total_allocated_bytes()
    ds = TrajectoryDataset(ds_path)
    pixel_bytes = sum(p.nbytes for p in ds._pixels)
    # the pixel arrays are views of the mapped files, not copies in Arrow's memory pool
    assert pa.total_allocated_bytes() - before < pixel_bytes / 4
    assert not ds._pixels[0].flags.owndata and not ds._pixels[0].flags.writeable


def test_same_seed_same_data_any_workers(ds_path, tmp_path):
    other = _collect(tmp_path / "b", workers=2)
    a, b = TrajectoryDataset(ds_path), TrajectoryDataset(other)
    assert a.content_hash == b.content_hash
    assert np.array_equal(a.state, b.state)
    c = TrajectoryDataset(_collect(tmp_path / "c", seed=1))
    assert not np.array_equal(a.state, c.state)


def test_frame_skip_blocks(ds_path):
    ds = TrajectoryDataset(ds_path)
    fs, L, k = 5, 3, 3
    view = SegmentView(ds, fs, L, k)
    # every anchor's segment stays inside its episode
    assert np.all(view.anchors + L * fs <= ds.ep_last[view.anchors])
    r = view.anchors[:1]
    rows = view.frame_rows(r)[0]
    assert list(rows[k - 1:]) == [r[0] + j * fs for j in range(L + 1)]
    assert rows[0] == max(ds.ep_first[r[0]], r[0] - 2 * fs)  # history clamped to episode start
    blocks = view.action_blocks(r)[0]  # (L, fs*A)
    assert blocks.shape == (L, fs * 2)
    np.testing.assert_array_equal(blocks[1].reshape(fs, 2), ds.action[r[0] + fs: r[0] + 2 * fs])


def test_truncated_shard_is_an_error(ds_path, tmp_path):
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(ds_path, bad)
    shard = sorted(bad.glob("shard-*.arrow"))[0]
    shard.write_bytes(shard.read_bytes()[:-100])
    with pytest.raises(DatasetError, match="truncated"):
        TrajectoryDataset(bad)


def test_corrupted_shard_is_an_error(ds_path, tmp_path):
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(ds_path, bad)
    shard = sorted(bad.glob("shard-*.arrow"))[1]
    data = bytearray(shard.read_bytes())
    data[len(data) // 2] ^= 0xFF
    shard.write_bytes(bytes(data))
    with pytest.raises(DatasetError, match="checksum"):
        TrajectoryDataset(bad)


@pytest.mark.parametrize("edit, match", [
    ("drop", "content hash does not match"),      # one shard left out, its counts adjusted
    ("twice", "listed 2 times"),                  # one shard listed twice, another dropped
    ("rename", "same checksum"),                  # one shard under two names
    ("episodes", "the shards hold 4"),            # the episode count edited
    ("rows", "!= the sum of its shards' rows"),   # the row count edited (and the hash kept)
])
def test_an_edited_manifest_is_a_damaged_input(ds_path, tmp_path, edit, match):
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(ds_path, bad)
    m = json.loads((bad / MANIFEST).read_text())
    first, second = m["shards"][0], m["shards"][1]
    if edit == "drop":
        m["shards"] = [first]
        m["rows"], m["episodes"], m["bytes"] = first["rows"], 2, first["bytes"]
    elif edit == "twice":
        m["shards"] = [first, first]
    elif edit == "rename":
        shutil.copyfile(bad / first["file"], bad / "shard-copy.arrow")
        m["shards"] = [first, {**first, "file": "shard-copy.arrow"}]
    elif edit == "episodes":
        m["episodes"] = 3
    else:
        m["rows"] += second["rows"]
    (bad / MANIFEST).write_text(json.dumps(m))
    with pytest.raises(DatasetError, match=match) as e:
        TrajectoryDataset(bad, verify=False)
    assert str(bad) in str(e.value) and "\n" not in str(e.value)


def test_mismatched_env_and_missing_manifest(ds_path, tmp_path):
    with pytest.raises(DatasetError, match="not rwm/PushT-v0"):
        TrajectoryDataset(ds_path, env_id="rwm/PushT-v0")
    with pytest.raises(DatasetError, match="no manifest"):
        TrajectoryDataset(tmp_path)


def test_interrupted_collection_is_not_complete_and_resumes(ds_path, tmp_path, monkeypatch):
    import envs.collect as col

    out = tmp_path / "ds"
    calls = {"n": 0}
    real = col._collect_shard

    def flaky(args):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        return real(args)

    monkeypatch.setattr(col, "_collect_shard", flaky)
    with pytest.raises(KeyboardInterrupt):
        _collect(out)
    assert not out.exists()  # nothing that looks complete
    assert len(list(out.with_name("ds.partial").glob("shard-*.arrow"))) == 1
    monkeypatch.setattr(col, "_collect_shard", real)
    _collect(out)
    assert TrajectoryDataset(out).content_hash == TrajectoryDataset(ds_path).content_hash


def test_policies_are_registered_per_env():
    from envs import DEFAULT_POLICY, POLICIES, make_policy
    from envs.config import ConfigError
    from harness.config import apply_overrides, make_config

    assert set(DEFAULT_POLICY) == set(POLICIES) and all(
        DEFAULT_POLICY[e] in POLICIES[e] for e in POLICIES)
    for env in POLICIES:  # make_config writes the default policy into the config
        assert make_config("smoke", env).data.policy == DEFAULT_POLICY[env]
    assert make_policy("pusht", "weak", action_scale=0.25).action_scale == 0.25
    with pytest.raises(ConfigError, match="unknown data.policy 'oracle' for pusht; choose from expert, weak"):
        apply_overrides(make_config("smoke", "pusht"), ["data.policy=oracle"])
    with pytest.raises(ConfigError, match="choose from expert"):
        make_policy("tworoom", "weak")


def test_manifest_carries_the_data_provenance(tmp_path):
    from envs.collect import collect
    from envs.dataset import TrajectoryDataset
    from envs.provenance import format_provenance

    data = DataConfig(policy="expert", episodes=2, episode_steps=60, resolution=16, seed=0,
                      workers=1, episodes_per_shard=1)
    out = collect("pusht", data, tmp_path / "ds")
    ds = TrajectoryDataset(out)
    prov = ds.manifest["provenance"]
    assert prov["policy"] == "pusht_expert" and prov["goal_offset"] == 25
    a = ds.action[~ds.last]
    np.testing.assert_allclose(prov["actions"]["std"], a.std(0), atol=1e-3)
    assert all(-1 <= c <= 1 for c in prov["actions"]["lag1_autocorr"])
    assert prov["actions"]["lag1_autocorr"][0] > 0.3  # expert moves are correlated in time
    motion = prov["motion_per_goal_offset"]
    assert set(motion) == {"agent", "block", "block_angle"} and motion["agent"]["unit"] == "px"
    # the block displacement is measured between rows 25 steps apart of the same episode
    same = ds.episode[25:] == ds.episode[:-25]
    d = np.linalg.norm(ds.probe_state[25:, 2:4] - ds.probe_state[:-25, 2:4], axis=1)[same]
    assert motion["block"]["mean"] == pytest.approx(d.mean(), rel=1e-3)
    assert 0.0 <= prov["already_solved_frac"] <= 1.0
    assert prov["already_solved_pairs"] == 2 * (61 - 25)
    assert any("already solved" in line for line in format_provenance(prov))
    # another eval.goal_offset: the block is computed for it once and kept beside the manifest
    from envs.provenance import provenance_for

    assert provenance_for(out, 25) == prov
    p40 = provenance_for(out, 40)
    assert p40["goal_offset"] == 40 and p40["already_solved_pairs"] == 2 * (61 - 40)
    d40 = np.linalg.norm(ds.probe_state[40:, 2:4] - ds.probe_state[:-40, 2:4], axis=1)
    same40 = ds.episode[40:] == ds.episode[:-40]
    assert p40["motion_per_goal_offset"]["block"]["mean"] == pytest.approx(d40[same40].mean(),
                                                                         rel=1e-3)
    assert (out / "provenance-o40.json").exists() and provenance_for(out, 40) == p40
    assert "motion per 40 steps" in " ".join(format_provenance(p40))
    TrajectoryDataset(out)  # the side file does not disturb the dataset's verification


def test_already_solved_fraction_counts_starts_that_hold_their_goal():
    from envs import make_env
    from envs.provenance import already_solved_fraction

    env = make_env("tworoom", resolution=16)
    states = np.zeros((4, env.get_state().shape[0]))
    states[:, :2] = [[30.0, 50.0], [30.0, 60.0], [30.0, 150.0], [30.0, 50.0]]
    # start 0 -> goal row 1 (10 px away: within 16 px) solved; start 1 -> row 2 (90 px) not
    assert already_solved_fraction(env, states, np.array([0, 1]), goal_offset=1) == 0.5


def test_render_every_keeps_the_simulation_and_renders_only_model_step_frames(tmp_path):
    kw = dict(policy="expert", episodes=2, episode_steps=20, resolution=16, seed=3, workers=1,
              episodes_per_shard=1)
    full = TrajectoryDataset(collect("tworoom", DataConfig(**kw), tmp_path / "a"))
    sparse = TrajectoryDataset(collect("tworoom", DataConfig(**kw, render_every=5),
                                       tmp_path / "b"))
    np.testing.assert_array_equal(full.state, sparse.state)
    np.testing.assert_array_equal(full.action, sparse.action)
    np.testing.assert_array_equal(full.proprio, sparse.proprio)
    assert sparse.render_every == 5 and full.render_every == 1
    np.testing.assert_array_equal(sparse.rendered, sparse.step % 5 == 0)
    rows = np.flatnonzero(sparse.rendered)
    np.testing.assert_array_equal(full.pixels(rows), sparse.pixels(rows))
    assert not sparse.pixels(np.flatnonzero(~sparse.rendered)).any()  # never rendered
    view = SegmentView(sparse, frame_skip=5, segment=2, history=3)
    assert np.all(sparse.rendered[view.frame_rows(view.anchors)])  # training reads images only
    with pytest.raises(DatasetError, match="multiple"):
        SegmentView(sparse, frame_skip=2, segment=2, history=1)


def test_a_dataset_pickles_as_its_folder(ds_path):
    """A DataLoader worker or a stage process receives the folder, not the mapped frames: the
    pickle is a few hundred bytes whatever the dataset's size, and the copy maps the same
    shards (its pixel arrays own no memory) with the same rows."""
    import pickle

    from models.data import SegmentSet

    ds = TrajectoryDataset(ds_path, env_id="rwm/TwoRoom-v0")
    pixel_bytes = sum(p.nbytes for p in ds._pixels)
    blob = pickle.dumps(ds)
    assert len(blob) < 1000 < pixel_bytes
    copy = pickle.loads(blob)
    assert not copy._pixels[0].flags.owndata
    assert np.array_equal(copy.pixels(np.arange(5)), ds.pixels(np.arange(5)))
    assert np.array_equal(copy.action, ds.action) and copy.env_id == ds.env_id
    view = SegmentView(ds, 5, 2, 3)
    sset = SegmentSet(view, view.anchors, np.zeros(2, np.float32), np.ones(2, np.float32))
    # the segment set carries its anchors by value (small), the dataset by folder
    assert len(pickle.dumps(sset)) < view.anchors.nbytes + 4000


def test_render_free_dataset_has_no_frames(tmp_path):
    """data.render=false: physics only, no pixels column; the probe states and actions are
    those of the rendered collection (the simulation does not depend on rendering), and asking
    for frames is an error naming the option."""
    data = DataConfig(policy="expert", episodes=EPISODES, episode_steps=STEPS, resolution=RES,
                      workers=1, episodes_per_shard=2, render=False)
    path = collect("tworoom", data, tmp_path / "state")
    ds = TrajectoryDataset(path, env_id="rwm/TwoRoom-v0")
    ref = TrajectoryDataset(_collect(tmp_path / "pixels"))
    assert not ds.has_frames and ref.has_frames
    assert json.loads((path / MANIFEST).read_text())["frames"] is False
    assert np.array_equal(ds.probe_state, ref.probe_state)
    assert np.array_equal(ds.action, ref.action)
    assert sum(e["bytes"] for e in ds.manifest["shards"]) < \
        sum(e["bytes"] for e in ref.manifest["shards"]) / 10
    with pytest.raises(DatasetError, match="data.render=false"):
        ds.pixels([0])
