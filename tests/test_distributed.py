"""Data-parallel training: 2 gloo ranks, from an episode store or from a TorchRL replay
buffer, split one global batch between them, take the same steps as one process with that
batch, hold identical weights, save the ordinary checkpoint and resume."""

from __future__ import annotations

import dataclasses
import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import torch.multiprocessing as mp

from tdm_mbrl.data import EpisodeStore
from tdm_mbrl.envs import collect
from tdm_mbrl.normalizer import fit_normalizer
from tdm_mbrl.train import TrainConfig, train_world_model
from tdm_mbrl.world_model import TransformerWorldModel, WorldModelConfig

ROOT = Path(__file__).resolve().parents[1]
# Constant lr, so a run that stops at step 3 and one resumed to step 6 follow one schedule.
CFG = TrainConfig(
    steps=6, batch_size=8, lr=3e-3, min_lr=3e-3, warmup_steps=0, val_every=3, val_windows=16,
    progress=False, seed=5,
)  # fmt: skip


def tiny_model() -> TransformerWorldModel:
    torch.manual_seed(0)
    cfg = WorldModelConfig(obs_dim=3, action_dim=1, n_layer=1, n_head=2, n_embd=16)
    return TransformerWorldModel(dataclasses.replace(cfg, context_length=8))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _train(store: str, source: str, **overrides) -> tuple[TransformerWorldModel, dict, list]:
    """Train :func:`tiny_model` for ``CFG`` (with ``overrides``) on the store at ``store`` or on
    a TorchRL replay buffer over it. Also returns, for every training step, the first
    observation of each window the model was fed, in batch order: which windows it trained on."""
    store_data = EpisodeStore.open(store)
    model = tiny_model()
    cfg = dataclasses.replace(CFG, **overrides)
    if source == "store":
        data, val_data = store_data, store_data
    else:  # validation windows come from the buffer too
        model.normalizer.load_state_dict(fit_normalizer(store_data).state_dict())
        cfg = dataclasses.replace(cfg, fit_normalizer=False)
        # 20-step episodes and strict 8-step slices; its own batch size is not the one drawn.
        data = store_data.replay_buffer(slice_len=8, batch_size=64, strict_length=True)
        val_data = None
    windows = []
    predict = model.predict_delta

    def recording(obs, *args, **kwargs):
        if torch.is_grad_enabled():  # a training step, not validation
            windows.append(obs[:, 0].detach().clone())
        return predict(obs, *args, **kwargs)

    model.predict_delta = recording
    history = train_world_model(model, data, cfg, val_data=val_data)
    del model.predict_delta
    return model, history, windows


def _rank_main(rank: int, world: int, port: int, store: str, out: str, runs: list) -> None:
    os.environ.update(
        RANK=str(rank), WORLD_SIZE=str(world), MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port)
    )
    from tdm_mbrl import distributed

    torch.set_num_threads(1)
    assert distributed.init_from_env(backend="gloo")
    try:
        for i, (source, overrides) in enumerate(runs):
            model, history, windows = _train(store, source, **overrides)
            torch.save(model.state_dict(), Path(out) / f"run{i}_rank{rank}.pt")
            torch.save(windows, Path(out) / f"run{i}_rank{rank}_windows.pt")
            (Path(out) / f"run{i}_rank{rank}.json").write_text(json.dumps(history["train_loss"]))
    finally:
        distributed.cleanup()


@pytest.fixture(scope="module")
def store_path(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("ddp") / "data"
    # 20-step episodes and 8-step windows: no padding, so the shards' means are the global one.
    collect("Pendulum-v1", 6, horizon=20, seed=0, path=path, num_workers=1, progress=False)
    return path


def test_two_gloo_ranks_equal_one_process_and_resume(store_path, tmp_path):
    # Both data sources in one pair of rank processes: starting them costs more than training.
    sources = ["store", "replay_buffer"]
    runs = []
    for source in sources:
        ckpt = str(tmp_path / f"ckpt_{source}")
        runs += [
            (source, {}),  # uninterrupted, 6 steps
            (source, {"steps": 3, "checkpoint_dir": ckpt}),  # "killed" after its step-3 checkpoint
            (source, {"checkpoint_dir": ckpt, "resume": True}),  # resumed to step 6
        ]
    args = (2, _free_port(), str(store_path), str(tmp_path), runs)
    mp.start_processes(_rank_main, args=args, nprocs=2, start_method="spawn", join=True)
    torch.set_num_threads(1)
    for k, source in enumerate(sources):
        _check_ranks_equal_one_process(store_path, tmp_path, source, first=3 * k)


def _check_ranks_equal_one_process(store_path, tmp_path, source, first):
    run0, run2, ckpt = f"run{first}", f"run{first + 2}", tmp_path / f"ckpt_{source}"
    single, single_loss, single_windows = _train(str(store_path), source)
    # Each step the ranks trained on disjoint halves of the global batch, rank 0 on the first:
    # together, in rank order, exactly the windows the one process trained on.
    shares = [torch.load(tmp_path / f"{run0}_rank{r}_windows.pt") for r in range(2)]
    assert len(shares[0]) == len(shares[1]) == len(single_windows) == CFG.steps
    for step, (a, b, whole) in enumerate(zip(*shares, single_windows, strict=True)):
        assert len(a) == len(b) == CFG.batch_size // 2, f"{source} step {step}: {len(a)}, {len(b)}"
        assert torch.equal(torch.cat([a, b]), whole), f"{source} step {step}: not one batch"
    ranks = [torch.load(tmp_path / f"{run0}_rank{r}.pt", weights_only=True) for r in range(2)]
    for name, value in single.state_dict().items():
        assert torch.equal(ranks[0][name], ranks[1][name]), name  # ranks hold one model
        # Summation order differs (two shards, then the all-reduce); Adam divides near-zero
        # gradients by their own scale, so a weight can move by ~1e-6 of its 3e-3 steps.
        torch.testing.assert_close(ranks[0][name], value, rtol=1e-4, atol=1e-5)
    ddp_loss = json.loads((tmp_path / f"{run0}_rank0.json").read_text())
    assert [s for s, _ in ddp_loss] == [s for s, _ in single_loss["train_loss"]]
    torch.testing.assert_close(
        torch.tensor([v for _, v in ddp_loss]),
        torch.tensor([v for _, v in single_loss["train_loss"]]),
        rtol=1e-5,
        atol=1e-7,
    )
    # Rank 0 wrote the ordinary checkpoint; the resumed run ends where the uninterrupted one did.
    last = TransformerWorldModel.load(ckpt / "last.pt")
    resumed = torch.load(tmp_path / f"{run2}_rank0.pt", weights_only=True)
    for name, value in ranks[0].items():
        torch.testing.assert_close(resumed[name], value, rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(last.state_dict()[name], value, rtol=1e-5, atol=1e-6)
    assert sorted(p.name for p in ckpt.iterdir()) == ["best.pt", "last.pt"]


def test_batch_that_does_not_split_over_the_ranks_is_refused(store_path):
    store = EpisodeStore.open(store_path)
    with pytest.raises(ValueError, match="does not split into 3 shards"):
        store.sample_windows(8, 4, torch.Generator(), shard=(0, 3))
    a = store.sample_windows(8, 4, torch.Generator().manual_seed(1))
    parts = [
        store.sample_windows(8, 4, torch.Generator().manual_seed(1), shard=(r, 2)) for r in (0, 1)
    ]
    assert torch.equal(torch.cat([p["observation"] for p in parts]), a["observation"])


@pytest.mark.slow
def test_torchrun_cli_trains_with_two_ranks(store_path, tmp_path):
    out = tmp_path / "out"
    cmd = [
        sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2",
        "--master-port", str(_free_port()), "-m", "tdm_mbrl", "train", "--data", str(store_path),
        "--out", str(out), "--train.steps", "4", "--train.batch-size", "8", "--model.n-layer",
        "1", "--model.n-embd", "16", "--model.n-head", "2", "--model.context-length", "8",
    ]  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    lines = [json.loads(x) for x in proc.stdout.splitlines() if x.startswith("{")]
    assert len(lines) == 1  # rank 0 alone reports
    model = TransformerWorldModel.load(lines[0]["checkpoint"])
    assert model.num_params() > 0


LIBRARY_SCRIPT = """
import sys, torch
from tdm_mbrl import distributed
from tdm_mbrl.data import EpisodeStore
from tdm_mbrl.normalizer import fit_normalizer
from tdm_mbrl.train import TrainConfig, train_world_model
from tdm_mbrl.world_model import TransformerWorldModel, WorldModelConfig

torch.manual_seed(0)
model = TransformerWorldModel(WorldModelConfig(3, 1, context_length=8, n_layer=1, n_head=2, n_embd=16))
store = EpisodeStore.open(sys.argv[1])
cfg = TrainConfig(steps=3, batch_size=8, val_every=3, val_windows=16, progress=False)
train_world_model(model, store, cfg, val_data=store)  # no set-up: the library joins the group
torch.save(model.state_dict(), f"{sys.argv[2]}/rank{distributed.rank()}.pt")
# One write per rank: two ranks' print() calls share the pipe and can interleave.
sys.stdout.write(f"world {distributed.world_size()}\\n")
sys.stdout.flush()
"""


@pytest.mark.slow
def test_library_call_under_torchrun_joins_the_group(store_path, tmp_path):
    script = tmp_path / "user_script.py"
    script.write_text(LIBRARY_SCRIPT)
    cmd = [
        sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2",
        "--master-port", str(_free_port()), str(script), str(store_path), str(tmp_path),
    ]  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.count("world 2") == 2
    a, b = (torch.load(tmp_path / f"rank{r}.pt", weights_only=True) for r in (0, 1))
    assert all(torch.equal(a[k], b[k]) for k in a)  # the ranks hold one model
