"""The episode store: flat whole episodes, windows inside one episode, read-only loading."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from tdm_mbrl.data import MASK_KEY, EpisodeStore, load_dataset, split_episodes
from tdm_mbrl.envs import collect
from tdm_mbrl.normalizer import Normalizer, fit_normalizer


def steps(lengths, obs_dim=2, action_dim=1, offset=0.0):
    """Flat steps of episodes with the given lengths; observation[0] is a global step counter."""
    n = sum(lengths)
    obs = torch.arange(n, dtype=torch.float32)[:, None].repeat(1, obs_dim) + offset
    episode = torch.cat([torch.full((k,), i) for i, k in enumerate(lengths)])
    return TensorDict(
        {
            "observation": obs,
            "action": torch.randn(n, action_dim),
            ("next", "observation"): obs + 1,
            ("next", "reward"): torch.ones(n, 1),
            "episode": episode,
        },
        batch_size=[n],
    )


def test_extend_renumbers_episodes_and_fills_keys():
    store = EpisodeStore.in_memory(2, 1, capacity=4)  # grows past its capacity
    assert store.extend(steps([3, 5])).tolist() == [0, 1]
    assert store.extend(steps([2]), tag=1).tolist() == [2]
    assert store.lengths.tolist() == [3, 5, 2] and store.starts.tolist() == [0, 3, 8]
    assert store.tags.tolist() == [0, 0, 1]
    s = store.steps
    assert s["episode"].tolist() == [0] * 3 + [1] * 5 + [2] * 2
    assert s["step"].tolist() == [0, 1, 2, 0, 1, 2, 3, 4, 0, 1]
    assert (s["reset_seed"] == -1).all() and not s["next", "done"].any()


def test_windows_never_cross_an_episode_and_short_episodes_are_masked():
    store = EpisodeStore.in_memory(2, 1)
    store.extend(steps([3, 40, 12, 9]))
    w = store.sample_windows(2000, 10, torch.Generator().manual_seed(0))
    assert w.batch_size == (2000, 10)
    mask = w[MASK_KEY]
    ep = w["episode"]
    for b in range(2000):
        assert (ep[b] == ep[b, -1]).all()  # padding repeats the episode's own first step
        real = w["step"][b][mask[b]]
        assert torch.equal(real, torch.arange(real[0], real[0] + len(real)))  # consecutive
    lengths = torch.tensor([3, 40, 12, 9])[ep[:, -1]]  # episodes shorter than the window
    assert mask.sum(-1).eq(lengths.clamp_max(10)).all()  # are left padded, real steps last
    assert all(mask[b, 10 - int(k) :].all() for b, k in enumerate(lengths.clamp_max(10)))
    # windows are uniform over (episode, start): 1 + 31 + 3 + 1 starts per episode
    counts = torch.bincount(ep[:, -1], minlength=4).float() / 2000
    assert torch.allclose(counts, torch.tensor([1, 31, 3, 1]) / 36, atol=0.03)


def test_tag_weights_mix_sources_without_copies():
    store = EpisodeStore.in_memory(2, 1)
    store.extend(steps([20] * 9))
    store.extend(steps([20]), tag=1)
    g = torch.Generator().manual_seed(0)
    plain = store.sample_windows(4000, 5, g)["episode"][:, 0]
    mixed = store.sample_windows(4000, 5, g, tag_weights={1: 9.0})["episode"][:, 0]
    assert abs((plain == 9).float().mean().item() - 0.1) < 0.03
    assert abs((mixed == 9).float().mean().item() - 0.5) < 0.03
    assert store.num_steps == 200


def test_torchrl_slice_sampler_samples_the_store():
    store = EpisodeStore.in_memory(2, 1)
    store.extend(steps([7, 30, 11]))
    batch = store.replay_buffer(slice_len=6, batch_size=60).sample()
    windows = batch.reshape(10, 6)
    assert (windows["episode"] == windows["episode"][:, :1]).all()


def test_on_disk_store_round_trip_and_read_only_loading(tmp_path):
    path = tmp_path / "store"
    store = EpisodeStore.create(path, 2, 1, meta={"what": "test"}, capacity=4)
    store.extend(steps([3, 6]))
    store.extend(steps([5]), tag=1)  # grows the files
    loaded = EpisodeStore.open(path)
    assert loaded.lengths.tolist() == [3, 6, 5] and loaded.tags.tolist() == [0, 0, 1]
    assert (loaded.steps == store.steps).all()
    assert loaded.meta["identity"] == {"what": "test"}
    # an in-place edit of a loaded dataset never reaches the files
    loaded.steps["observation"][0] = float("nan")
    assert np.isfinite(np.load(path / "steps" / "observation.npy")).all()
    assert torch.isfinite(EpisodeStore.open(path).steps["observation"]).all()
    with pytest.raises(ValueError, match="read-only"):
        loaded.extend(steps([2]))


def test_uncommitted_steps_are_invisible(tmp_path):
    store = EpisodeStore.create(tmp_path / "s", 2, 1)
    store.extend(steps([4]))
    store.extend(steps([5]), commit=False)  # a writer killed before its commit
    again = EpisodeStore.open(tmp_path / "s")
    assert again.num_episodes == 1 and again.num_steps == 4


def test_corrupt_or_missing_store_gives_clear_errors(tmp_path):
    with pytest.raises(ValueError, match="does not exist"):
        EpisodeStore.open(tmp_path / "nope")
    path = tmp_path / "s"
    EpisodeStore.create(path, 2, 1, capacity=8).extend(steps([4, 4]))
    (path / "steps" / "action.npy").write_bytes(b"garbage")
    with pytest.raises(ValueError, match="action.npy"):
        EpisodeStore.open(path)
    path2 = tmp_path / "s2"
    EpisodeStore.create(path2, 2, 1, capacity=8).extend(steps([4, 4]))
    (path2 / "progress.json").write_text(json.dumps({"steps": 100, "episodes": 2}))
    with pytest.raises(ValueError, match="corrupt"):
        EpisodeStore.open(path2)
    (path2 / "meta.json").write_text("{")
    with pytest.raises(ValueError, match="corrupt"):
        EpisodeStore.open(path2)
    with pytest.raises(ValueError, match="not empty"):
        EpisodeStore.create(path2, 2, 1)


def test_bad_steps_are_refused_and_nothing_is_stored():
    store = EpisodeStore.in_memory(2, 1)
    bad = steps([4])
    bad["observation"][1, 0] = float("inf")
    with pytest.raises(ValueError, match="observation.*NaN or inf"):
        store.extend(bad)
    with pytest.raises(ValueError, match="shape"):
        store.extend(steps([4], obs_dim=3))
    assert store.num_steps == 0


def test_split_is_disjoint_deterministic_and_copies_nothing():
    store = collect("Pendulum-v1", 40, horizon=3, num_workers=1, progress=False)
    train, val, test = store.split(seed=1)
    assert [p.num_episodes for p in (train, val, test)] == [36, 2, 2]
    ids = [set(p.steps["episode"].tolist()) for p in (train, val, test)]
    assert ids[0].isdisjoint(ids[1]) and ids[0].isdisjoint(ids[2]) and ids[1].isdisjoint(ids[2])
    assert set.union(*ids) == set(range(40))
    parts = (train.starts // 3, val.starts // 3, test.starts // 3)
    assert all(np.array_equal(a, b) for a, b in zip(split_episodes(40, seed=1), parts, strict=True))
    assert not np.array_equal(split_episodes(40, seed=2)[1], split_episodes(40, seed=1)[1])
    w = train.sample_windows(64, 3, torch.Generator().manual_seed(0))
    assert set(w["episode"].flatten().tolist()) <= ids[0]
    with pytest.raises(ValueError, match="sum to 1"):
        split_episodes(10, (0.5, 0.4))


def test_fit_normalizer_matches_normalizer_fit_on_the_padded_episodes():
    store = collect("Acrobot-v1", 5, horizon=40, num_workers=1, progress=False)
    streamed = fit_normalizer(store)
    direct = Normalizer.fit(store.episodes())
    for name, value in streamed.state_dict().items():
        assert torch.allclose(value, direct.state_dict()[name], atol=1e-4), name


def test_load_dataset_refuses_an_incomplete_collection(tmp_path):
    path = tmp_path / "d"
    store = EpisodeStore.create(path, 3, 1, meta={"num_trajectories": 3})
    store.extend(steps([4, 4], obs_dim=3))
    with pytest.raises(ValueError, match="incomplete: 2 of 3"):
        load_dataset(path)


def test_to_memory_copies_a_view_with_its_tags_and_leaves_the_source_alone():
    store = EpisodeStore.in_memory(2, 1)
    store.extend(steps([3, 5]))
    store.extend(steps([2, 4], offset=100.0), tag=1)
    store.extend(steps([6], offset=200.0))
    view = store.subset([4, 2, 0, 3])  # tags 0, 1, 0, 1
    copy = view.to_memory()
    assert copy.writable and copy.num_episodes == 4
    assert copy.tags.tolist() == [0, 1, 0, 1] and copy.lengths.tolist() == [6, 2, 3, 4]
    a, b = view.steps, copy.steps
    assert torch.equal(a["observation"], b["observation"]) and torch.equal(a["step"], b["step"])
    assert b["episode"].tolist() == [0] * 6 + [1] * 2 + [2] * 3 + [3] * 4
    copy.extend(steps([7]), tag=1)
    assert copy.num_episodes == 5 and store.num_episodes == 5 and view.num_episodes == 4
    assert copy.meta["identity"] == store.meta["identity"]


def test_on_disk_windows_read_with_pread_equal_the_in_memory_ones(tmp_path):
    disk = EpisodeStore.create(tmp_path / "s", 2, 1)
    disk.extend(steps([3, 40, 12, 9]))
    disk.extend(steps([25], offset=500.0), tag=1)
    ro = EpisodeStore.open(tmp_path / "s")
    assert not ro.writable
    mem = ro.to_memory()
    weights = {0: 1.0, 1: 4.0}
    a = ro.sample_windows(300, 10, torch.Generator().manual_seed(3), tag_weights=weights)
    b = mem.sample_windows(300, 10, torch.Generator().manual_seed(3), tag_weights=weights)
    assert (a == b).all()
    view = ro.split((0.6, 0.4), seed=1)[0]
    flat, copy = view.steps, view.to_memory().steps  # the copy renumbers episodes 0..n-1
    for key in ("observation", "action", ("next", "observation"), "step", ("next", "reward")):
        assert torch.equal(flat[key], copy[key]), key
    # Only the keys asked for are read.
    c = ro.sample_windows(4, 10, torch.Generator(), keys=("observation",))
    assert set(c.keys(True, True)) == {"observation", MASK_KEY}


def test_row_blocks_cover_the_episodes_in_order_in_bounded_blocks():
    store = EpisodeStore.in_memory(2, 1)
    store.extend(steps([3, 40, 12, 9, 1, 5]))
    view = store.subset([5, 1, 2, 4, 0])
    blocks = list(view._row_blocks(10))
    assert np.array_equal(np.concatenate(blocks), view._rows())
    # At most 10 rows, or one episode longer than that alone: [5], [40], [12], [1, 3].
    assert [len(b) for b in blocks] == [5, 40, 12, 4]


def test_repr_names_env_episodes_steps_dims_and_path(tmp_path):
    path = tmp_path / "pendulum"
    store = collect("Pendulum-v1", 3, horizon=5, num_workers=1, progress=False, path=path)
    assert repr(store) == (
        "EpisodeStore(env='Pendulum-v1', episodes=3, steps=15, obs_dim=3, action_dim=1, "
        f"path='{path}')"
    )
    assert repr(store.subset([0, 2])).endswith(
        f"episodes=2, steps=10, obs_dim=3, action_dim=1, view_of='{path}')"
    )
    memory = EpisodeStore.in_memory(2, 1)
    memory.extend(steps([4, 3]))
    assert (
        str(memory)
        == "EpisodeStore(episodes=2, steps=7, obs_dim=2, action_dim=1, path='in memory')"
    )


def test_a_collection_grows_and_trajectory_i_keeps_its_seed(tmp_path):
    path = tmp_path / "d"
    collect("Pendulum-v1", 2, horizon=6, num_workers=1, progress=False, path=path)
    with pytest.raises(ValueError, match="read-only"):
        EpisodeStore.open(path).grow_collection(4)
    store = EpisodeStore.open(path, writable=True)
    with pytest.raises(ValueError, match="can only grow it"):
        store.grow_collection(1)
    store.grow_collection(4)
    with pytest.raises(ValueError, match="incomplete: 2 of 4"):
        load_dataset(path)  # until collect, with the new count, adds the rest
    grown = collect("Pendulum-v1", 4, horizon=6, num_workers=1, progress=False, path=path)
    fresh = collect("Pendulum-v1", 4, horizon=6, num_workers=1, progress=False)
    assert grown.num_episodes == 4 and grown.meta["identity"]["num_trajectories"] == 4
    for key in fresh.steps.keys(include_nested=True, leaves_only=True):
        assert torch.equal(grown.steps[key], fresh.steps[key]), key


def test_a_script_that_trains_on_a_store_exits_silently(tmp_path):
    # The pread readers close their files at exit without an ignored exception on stderr,
    # which a __del__ run during interpreter shutdown (with ``os`` torn down) printed.
    script = (
        "import sys\n"
        "from tdm_mbrl import TrainConfig, TransformerWorldModel, WorldModelConfig\n"
        "from tdm_mbrl import train_world_model\n"
        "from tdm_mbrl.data import EpisodeStore\n"
        "train, val = EpisodeStore.open(sys.argv[1]).split((0.5, 0.5), seed=0)\n"
        "cfg = WorldModelConfig(obs_dim=2, action_dim=1, context_length=4, n_layer=1, n_embd=8)\n"
        "train_world_model(TransformerWorldModel(cfg), train, TrainConfig(steps=1, "
        "batch_size=2, progress=False), val_data=val)\n"
    )
    disk = EpisodeStore.create(tmp_path / "s", 2, 1)
    disk.extend(steps([5, 7, 6, 8]))
    run = subprocess.run(
        [sys.executable, "-c", script, str(tmp_path / "s")], capture_output=True, text=True
    )
    assert run.returncode == 0 and run.stderr == "", run.stderr
