from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, ReplayBuffer, SliceSampler

from tdm_mbrl.data import EpisodeStore
from tdm_mbrl.loss import WorldModelLoss
from tdm_mbrl.train import TrainConfig, lr_at, train_world_model
from tdm_mbrl.world_model import TransformerWorldModel, WorldModelConfig

A = torch.tensor([[0.95, 0.2], [-0.2, 0.95]])
B = torch.tensor([[0.0], [0.5]])


def linear_system(n: int, t: int, seed: int) -> TensorDict:
    """Trajectories ``[N, T]`` of x_{t+1} = A x_t + B u_t under random actions."""
    gen = torch.Generator().manual_seed(seed)
    x = torch.randn(n, 2, generator=gen)
    u = torch.rand(n, t, 1, generator=gen) * 2 - 1
    xs = []
    for k in range(t + 1):
        xs.append(x)
        if k < t:
            x = x @ A.T + u[:, k] @ B.T
    xs = torch.stack(xs, 1)  # (N, T+1, 2)
    return TensorDict(
        {
            "observation": xs[:, :-1],
            "action": u,
            ("next", "observation"): xs[:, 1:],
            "episode": torch.arange(n)[:, None].expand(n, t).clone(),
        },
        batch_size=[n, t],
    )


def as_store(windows: TensorDict) -> EpisodeStore:
    n, t = windows.batch_size
    windows = windows.clone()
    windows["episode"] = torch.arange(n)[:, None].expand(n, t)
    store = EpisodeStore.in_memory(windows["observation"].shape[-1], windows["action"].shape[-1])
    store.extend(windows.reshape(-1))
    return store


def tiny_model(context: int = 8) -> TransformerWorldModel:
    torch.manual_seed(0)
    return TransformerWorldModel(
        WorldModelConfig(
            obs_dim=2, action_dim=1, context_length=context, n_layer=2, n_embd=32, n_head=2
        )
    )


def relative_one_step_error(predict, data: TensorDict) -> float:
    """One-step MSE divided by the mean squared true change: 1.0 for copying the input."""
    obs, act, nxt = data["observation"], data["action"], data["next", "observation"]
    err = (predict(obs, act) - nxt).pow(2).mean()
    return float(err / (nxt - obs).pow(2).mean())


def test_target_alignment_on_a_linear_system():
    train, test = linear_system(96, 32, seed=0), linear_system(16, 8, seed=1)
    model = tiny_model()
    cfg = TrainConfig(
        steps=250, batch_size=32, lr=3e-3, warmup_steps=20, val_every=250, progress=False
    )
    train_world_model(model, as_store(train), cfg)
    model.eval()
    with torch.no_grad():
        learned = relative_one_step_error(model.predict_next, test)
    copy_input = relative_one_step_error(lambda obs, act: obs, test)
    assert learned < 0.05, learned
    assert copy_input >= 0.05, copy_input  # the paper's off-by-one target fails this check


def test_loss_scores_step_t_against_next_state():
    data = linear_system(4, 8, seed=2)
    model = tiny_model()
    with torch.no_grad():
        model.head.weight.zero_()
        model.head.bias.zero_()  # predicts the mean normalized delta: zero
    out = WorldModelLoss(model)(data)
    target = model.normalizer.norm_delta(data["next", "observation"] - data["observation"])
    torch.testing.assert_close(out["loss_world_model"], target.pow(2).mean())


def test_loss_module_fed_by_torchrl_replay_buffer_with_slice_sampler():
    data = linear_system(16, 40, seed=3)
    model = tiny_model()
    rb = ReplayBuffer(
        storage=LazyTensorStorage(data.numel()),
        sampler=SliceSampler(slice_len=8, traj_key="episode", strict_length=True),
        batch_size=64,
    )
    rb.extend(data.reshape(-1))
    loss_fn = WorldModelLoss(model, slice_len=8)
    opt = torch.optim.AdamW(loss_fn.parameters(), lr=3e-3)
    torch.manual_seed(0)
    first = None
    for _ in range(60):
        batch = rb.sample()
        assert batch.batch_size == (64,)
        ep = batch["episode"].reshape(-1, 8)
        assert (ep == ep[:, :1]).all()  # each window comes from one trajectory
        loss = loss_fn(batch)["loss_world_model"]
        first = loss.item() if first is None else first
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert loss.item() < 0.5 * first
    with pytest.raises(ValueError, match="multiple of slice_len"):
        loss_fn(data.reshape(-1)[:10])


def test_kstep_loss_is_reported():
    data = linear_system(8, 8, seed=4)
    out = WorldModelLoss(tiny_model(), kstep=3)(data)
    assert set(out.keys()) == {"loss_world_model", "loss_kstep"}
    assert math.isfinite(out["loss_kstep"].item())


def test_wrong_inputs_raise():
    data = as_store(linear_system(8, 16, seed=5))
    wrong = TransformerWorldModel(
        WorldModelConfig(obs_dim=3, action_dim=1, context_length=8, n_layer=1)
    )
    with pytest.raises(ValueError, match="dimension 2, the model expects 3"):
        train_world_model(wrong, data, TrainConfig(steps=1, progress=False))
    with pytest.raises(ValueError, match="EpisodeStore or a TorchRL ReplayBuffer"):
        train_world_model(tiny_model(), linear_system(8, 16, seed=5), TrainConfig(steps=1))
    with pytest.raises(ValueError, match="keep"):
        train_world_model(tiny_model(), data, TrainConfig(steps=1, keep="first"))


def test_keep_best_or_last_weights_and_device_none_keeps_the_model_device():
    data = as_store(linear_system(24, 16, seed=7))
    cfg = TrainConfig(steps=30, batch_size=8, warmup_steps=2, val_every=10, progress=False)
    last = tiny_model()
    hist = train_world_model(last, data, cfg)
    assert hist["kept"] == "last" and cfg.device is None and last.device.type == "cpu"
    best = tiny_model()
    hist_best = train_world_model(best, data, TrainConfig(**{**cfg.__dict__, "keep": "best"}))
    assert hist_best["kept"] == "best"
    val = dict(hist_best["val_loss"])
    if hist_best["best_step"] != 30:  # the best weights differ from the last ones
        assert val[hist_best["best_step"]] < val[30]
        assert any(
            not torch.equal(a, b) for a, b in zip(last.parameters(), best.parameters(), strict=True)
        )


def test_loss_module_set_keys_round_trip_and_mask_key():
    data = linear_system(4, 8, seed=8)
    model = tiny_model()
    loss_fn = WorldModelLoss(model)
    renamed = TensorDict(
        {
            "obs": data["observation"],
            "act": data["action"],
            ("nxt", "obs"): data["next", "observation"],
        },
        batch_size=data.batch_size,
    )
    loss_fn.set_keys(observation="obs", action="act", next_observation=("nxt", "obs"), mask="valid")
    assert loss_fn.in_keys == ["obs", "act", ("nxt", "obs"), "valid"]
    a = loss_fn(renamed)["loss_world_model"]
    loss_fn.set_keys(observation=None, action=None, next_observation=None, mask=None)
    assert loss_fn.tensor_keys.observation == "observation"
    assert loss_fn.tensor_keys.mask == ("collector", "mask")
    torch.testing.assert_close(a, loss_fn(data)["loss_world_model"])
    # masked steps do not count; reduction "none" gives per-step losses that zero them
    mask = torch.ones(4, 8, dtype=torch.bool)
    mask[:, :3] = False
    data["collector", "mask"] = mask
    per_step = WorldModelLoss(model, reduction="none")(data)["loss_world_model"]
    assert per_step.shape == (4, 8) and (per_step[:, :3] == 0).all()
    torch.testing.assert_close(
        WorldModelLoss(model)(data)["loss_world_model"], per_step[:, 3:].mean()
    )
    with pytest.raises(ValueError, match="not an accepted tensordict key"):
        loss_fn.set_keys(value="v")
    with pytest.raises(ValueError, match="unknown reduction"):
        WorldModelLoss(model, reduction="max")


def test_kstep_weight_lives_in_the_loss_module():
    data = linear_system(8, 8, seed=4)
    one = WorldModelLoss(tiny_model(), kstep=3)(data)["loss_kstep"]
    three = WorldModelLoss(tiny_model(), kstep=3, kstep_weight=3.0)(data)["loss_kstep"]
    torch.testing.assert_close(three, 3 * one)


def test_resume_continues_exactly(tmp_path, monkeypatch):
    data = as_store(linear_system(24, 16, seed=6))
    cfg = TrainConfig(
        steps=20,
        batch_size=8,
        warmup_steps=5,
        val_every=10,
        progress=False,
        checkpoint_dir=str(tmp_path / "a"),
    )
    straight = tiny_model()
    train_world_model(straight, data, cfg)

    interrupted = TrainConfig(**{**cfg.__dict__, "checkpoint_dir": str(tmp_path / "b")})
    calls = {"n": 0}
    original = EpisodeStore.sample_windows

    def crash_after_ten(self, *args, **kwargs):
        calls["n"] += 1
        if calls["n"] > 12:  # two blocks of validation windows, then ten training steps
            raise KeyboardInterrupt
        return original(self, *args, **kwargs)

    monkeypatch.setattr(EpisodeStore, "sample_windows", crash_after_ten)
    with pytest.raises(KeyboardInterrupt):
        train_world_model(tiny_model(), data, interrupted)
    monkeypatch.setattr(EpisodeStore, "sample_windows", original)
    # last.pt is an ordinary checkpoint too
    assert TransformerWorldModel.load(tmp_path / "b" / "last.pt").checkpoint_extra["step"] == 10

    resumed = tiny_model()  # a fresh process starts from fresh weights
    hist = train_world_model(resumed, data, TrainConfig(**{**interrupted.__dict__, "resume": True}))
    assert hist["steps"] == 20 and len(hist["train_loss"]) == 20
    for a, b in zip(straight.parameters(), resumed.parameters(), strict=True):
        torch.testing.assert_close(a, b)
    best = TransformerWorldModel.load(tmp_path / "b" / "best.pt")
    assert best.checkpoint_extra["step"] in (10, 20)

    # A last.pt of another run is refused, naming what differs; more steps are allowed.
    other = TrainConfig(**{**interrupted.__dict__, "resume": True, "lr": 3e-3})
    with pytest.raises(ValueError, match=r"another run \(differs in lr\)"):
        train_world_model(tiny_model(), data, other)
    with pytest.raises(ValueError, match=r"differs in data"):
        train_world_model(
            tiny_model(),
            data.subset(range(20)),
            TrainConfig(**{**interrupted.__dict__, "resume": True}),
        )
    longer = TrainConfig(**{**interrupted.__dict__, "resume": True, "steps": 22})
    assert train_world_model(tiny_model(), data, longer)["steps"] == 22


def test_schedule_and_paper_preset():
    cfg = TrainConfig(steps=100, warmup_steps=10, lr=1e-3, min_lr=1e-5)
    assert lr_at(0, cfg) == pytest.approx(1e-4)
    assert lr_at(10, cfg) == pytest.approx(1e-3)
    assert lr_at(100, cfg) == pytest.approx(1e-5)
    paper = TrainConfig.paper()
    assert (paper.lr, paper.steps, paper.batch_size, paper.weight_decay) == (0.1, 600, 64, 1e-4)
    # Decision Transformer's scheduler: linear warmup over 10,000 steps, then constant.
    assert lr_at(0, paper) == pytest.approx(1e-5) and lr_at(599, paper) == pytest.approx(6e-3)
    assert lr_at(20_000, TrainConfig.paper(steps=30_000)) == pytest.approx(0.1)
    assert lr_at(0, TrainConfig.paper(warmup_steps=0)) == pytest.approx(0.1)
    assert lr_at(599, TrainConfig.paper(lr=0.01, warmup_steps=0)) == pytest.approx(0.01)
    # A floor above the peak would turn the cosine decay into a climb.
    with pytest.raises(ValueError, match="min_lr=0.01 is above lr=0.001"):
        TrainConfig(lr=1e-3, min_lr=1e-2)
    # min_lr=None holds the lr after the warm-up at whatever lr is set.
    held = TrainConfig(lr=3e-4, min_lr=None, warmup_steps=0, steps=100)
    assert lr_at(0, held) == lr_at(99, held) == 3e-4 and held.floor_lr == 3e-4
    assert paper.min_lr is None and TrainConfig.paper(lr=0.01).floor_lr == 0.01


def test_smooth_l1_loss_option():
    torch.manual_seed(0)
    model = TransformerWorldModel(WorldModelConfig(obs_dim=3, action_dim=1, n_layer=1))
    td = TensorDict(
        {
            "observation": torch.randn(4, 6, 3),
            "action": torch.randn(4, 6, 1),
            ("next", "observation"): torch.randn(4, 6, 3) * 5,
        },
        batch_size=[4, 6],
    )
    mse = WorldModelLoss(model)(td)["loss_world_model"]
    sl1 = WorldModelLoss(model, loss="smooth_l1")(td)["loss_world_model"]
    # Large errors: smooth L1 grows linearly, so it is far below the MSE.
    assert 0 < sl1.item() < mse.item()
    with pytest.raises(ValueError, match="unknown loss 'huber'"):
        WorldModelLoss(model, loss="huber")
    with pytest.raises(ValueError, match="unknown loss"):
        train_world_model(model, as_store(td), TrainConfig(steps=1, loss="l2", progress=False))


# --- what a new user met -----------------------------------------------------------------------
def _small(context: int = 8) -> TransformerWorldModel:
    torch.manual_seed(0)
    cfg = WorldModelConfig(obs_dim=2, action_dim=1, context_length=context, n_layer=1, n_embd=16)
    return TransformerWorldModel(cfg)


QUICK = dict(steps=2, batch_size=4, warmup_steps=1, val_every=2, val_windows=8, progress=False)


def test_a_context_longer_than_every_episode_trains_on_episode_long_windows_and_says_so():
    """Clipped, with a warning: the padding of a longer window is never seen, so the run is
    the one with episode-long windows, at a fraction of the cost."""
    store = as_store(linear_system(6, 10, seed=11))
    long = _small(context=64)
    with pytest.warns(UserWarning, match=r"longer than every episode \(at most 10 steps\)"):
        train_world_model(long, store, TrainConfig(**QUICK))
    same = _small(context=64)
    train_world_model(same, store, TrainConfig(**QUICK, window=10))
    for name, value in long.state_dict().items():
        assert torch.equal(value, same.state_dict()[name]), name


def _buffer(store: EpisodeStore, slice_len: int = 8) -> ReplayBuffer:
    rb = ReplayBuffer(
        storage=LazyTensorStorage(store.num_steps),
        sampler=SliceSampler(slice_len=slice_len, traj_key="episode", strict_length=True),
    )
    rb.extend(store.steps.clone())
    return rb


def test_training_on_a_replay_buffer_fits_the_normalizer():
    from tdm_mbrl.normalizer import fit_normalizer

    store = as_store(linear_system(12, 30, seed=12))
    model = _small()
    train_world_model(model, _buffer(store), TrainConfig(**QUICK))  # fit_normalizer: default
    exact = fit_normalizer(store)  # on every step; the buffer's on windows of its sampler
    for name in ("obs", "act", "delta"):
        torch.testing.assert_close(
            getattr(model.normalizer, f"{name}_std"),
            getattr(exact, f"{name}_std"),
            rtol=0.1,
            atol=0,
        )
        mean_err = getattr(model.normalizer, f"{name}_mean") - getattr(exact, f"{name}_mean")
        assert bool((mean_err.abs() < 0.1 * getattr(exact, f"{name}_std")).all()), name


def test_an_unfitted_normalizer_that_is_not_fitted_is_a_warning():
    store = as_store(linear_system(6, 20, seed=13))
    cfg = TrainConfig(**QUICK, fit_normalizer=False)
    with pytest.warns(UserWarning, match="normalizer was never fitted"):
        train_world_model(_small(), _buffer(store), cfg)
    with pytest.warns(UserWarning, match="normalizer was never fitted"):
        train_world_model(_small(), store, cfg)


def test_training_logs_to_the_users_torchrl_logger(tmp_path):
    from torchrl.record.loggers import CSVLogger

    store = as_store(linear_system(6, 20, seed=14))
    logger = CSVLogger(exp_name="mine", log_dir=str(tmp_path))
    train_world_model(_small(), store, TrainConfig(**QUICK), logger=logger)
    scalars = tmp_path / "mine" / "scalars"
    rows = (scalars / "train_loss.csv").read_text().split()
    assert [int(r.split(",")[0]) for r in rows] == [1, 2]
    assert (scalars / "val_loss.csv").read_text().startswith("2,")
    assert list((tmp_path / "mine" / "texts").iterdir())  # the config, as hyperparameters
    # Without one, cfg.log_dir still gets TorchRL's CSVLogger.
    train_world_model(_small(), store, TrainConfig(**QUICK, log_dir=str(tmp_path / "own")))
    assert (tmp_path / "own" / "train" / "scalars" / "train_loss.csv").exists()


# --- early stopping ------------------------------------------------------------------------

STOP = dict(steps=60, batch_size=16, warmup_steps=2, val_every=5, val_windows=32, progress=False)


def _mlp():
    from tdm_mbrl.baselines import MLPDynamics

    torch.manual_seed(0)
    return MLPDynamics(2, 1, hidden=16, layers=1)


def test_early_stopping_stops_records_the_step_and_keeps_the_best(tmp_path):
    from tdm_mbrl.dynamics import load_checkpoint

    data = as_store(linear_system(24, 16, seed=7))
    # Only a 99 % drop counts: the first validation improves, the next two do not.
    cfg = TrainConfig(**STOP, keep="best", patience=2, min_improvement=0.99,
                      checkpoint_dir=str(tmp_path))  # fmt: skip
    model = _mlp()
    hist = train_world_model(model, data, cfg)
    assert hist["stopped_at"] == hist["steps"] == 15 == hist["train_loss"][-1][0]
    assert [s for s, _ in hist["val_loss"]] == [5, 10, 15] and hist["since_improved"] == 2
    # A single model is one member; its losses are the validation losses.
    assert [m for (m,) in hist["member_val_loss"]] == pytest.approx(
        [v for _, v in hist["val_loss"]]
    )
    best = load_checkpoint(tmp_path / "best.pt")
    assert best["extra"]["step"] == hist["best_step"]
    assert all(torch.equal(v, best["state_dict"][k]) for k, v in model.state_dict().items())
    # Resumed, a stopped run stays stopped and gives back the same best weights.
    again = _mlp()
    hist2 = train_world_model(again, data, TrainConfig(**{**cfg.__dict__, "resume": True}))
    assert hist2["steps"] == 15 and hist2["stopped_at"] == 15
    assert all(torch.equal(v, best["state_dict"][k]) for k, v in again.state_dict().items())


def test_an_ensemble_stops_when_no_member_improves():
    from tdm_mbrl.baselines import ProbabilisticEnsemble

    torch.manual_seed(0)
    ens = ProbabilisticEnsemble(members=3, obs_dim=2, action_dim=1, hidden=8, layers=1)
    data = as_store(linear_system(24, 16, seed=7))
    cfg = TrainConfig(**STOP, loss="gaussian_nll", window=1, keep="best", patience=1,
                      min_improvement=0.99)  # fmt: skip
    hist = ens.fit(data, cfg)
    assert hist["stopped_at"] == 10 and [len(m) for m in hist["member_val_loss"]] == [3, 3]
    sums = [sum(m) for m in hist["member_val_loss"]]
    assert sums == pytest.approx([v for _, v in hist["val_loss"]])


def test_a_validation_improves_when_any_member_beats_its_own_reference():
    from tdm_mbrl.train import _no_member_improved

    cfg = TrainConfig(patience=2, min_improvement=0.1)
    h = {"member_val_loss": [], "member_reference": None, "since_improved": 0}
    assert not _no_member_improved(h, [1.0, 1.0], cfg)  # the first validation improves
    assert not _no_member_improved(h, [0.95, 0.95], cfg) and h["since_improved"] == 1
    # Member 0 is now 15 % below its reference: slow gains add up until they count.
    assert not _no_member_improved(h, [0.85, 1.2], cfg) and h["since_improved"] == 0
    assert h["member_reference"] == [0.85, 1.0]
    assert not _no_member_improved(h, [0.8, 0.95], cfg)
    assert _no_member_improved(h, [0.8, 0.95], cfg)  # two validations in a row without


def test_early_stopping_off_by_default_changes_no_run():
    assert TrainConfig().patience is None
    # Off, and on but never triggered: the same steps and weights.
    data = as_store(linear_system(24, 16, seed=7))
    off, never = _mlp(), _mlp()
    h_off = train_world_model(off, data, TrainConfig(**{**STOP, "steps": 20}))
    h_on = train_world_model(never, data, TrainConfig(**{**STOP, "steps": 20}, patience=10**6))
    assert h_off["stopped_at"] is None and h_on["stopped_at"] is None
    assert "member_val_loss" not in h_off and h_off["train_loss"] == h_on["train_loss"]
    assert all(torch.equal(a, b) for a, b in zip(off.parameters(), never.parameters(), strict=True))
    assert [v for _, v in h_off["val_loss"]] == pytest.approx([v for _, v in h_on["val_loss"]])
