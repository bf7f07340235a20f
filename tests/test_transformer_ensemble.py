"""The transformer ensemble: distinct members from their own seeds and bootstrap resamples,
predictions and rollouts equal to its members', trajectory sampling (candidate c on member
c % E) equal to each member's own imagine, open-loop scores the members' mean, checkpoints and
the train-or-load cache."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from tdm_mbrl.baselines import MLPEnsemble
from tdm_mbrl.cache import train_or_load
from tdm_mbrl.data import MASK_KEY
from tdm_mbrl.dynamics import DynamicsModel, load_checkpoint
from tdm_mbrl.evaluate import horizon_errors, paper_protocol
from tdm_mbrl.loss import WorldModelLoss
from tdm_mbrl.seeds import MEMBER_SEED_OFFSET, member_seed
from tdm_mbrl.train import TrainConfig
from tdm_mbrl.transformer_ensemble import TransformerEnsemble
from tdm_mbrl.world_model import TransformerWorldModel, WorldModelConfig

OBS, ACT = 3, 1
CFG = WorldModelConfig(OBS, ACT, context_length=8, n_layer=1, n_head=2, n_embd=16)
TRAIN = TrainConfig(steps=2, batch_size=4, warmup_steps=1, val_every=2, progress=False)


def randomize(model: TransformerWorldModel, seed: int) -> None:
    """Normalizer statistics far from the identity, so every path through them is used."""
    g = torch.Generator().manual_seed(seed)
    norm = model.normalizer
    for name in ("obs", "act", "delta"):
        getattr(norm, f"{name}_mean").copy_(
            torch.randn(getattr(norm, f"{name}_mean").shape, generator=g)
        )
        getattr(norm, f"{name}_std").copy_(
            torch.rand(getattr(norm, f"{name}_std").shape, generator=g) + 0.5
        )


def ensemble(members: int = 3) -> TransformerEnsemble:
    ens = TransformerEnsemble(CFG, members=members, seed=0)
    for i, m in enumerate(ens.members):
        randomize(m, i)
    return ens.eval()


def history(b: int = 2, t: int = 3) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(1)
    mask = torch.ones(b, t, dtype=torch.bool)
    mask[0, 0] = False  # one history starts an episode: left padding
    return torch.randn(b, t, OBS, generator=g), torch.randn(b, t - 1, ACT, generator=g), mask


@pytest.fixture
def store_of(random_store):
    """``store_of(n=8, t=10)``: noise episodes of this file's dimensions."""
    return lambda n=8, t=10: random_store(n, t, OBS, ACT)


def test_members_start_from_their_own_seeds():
    ens = TransformerEnsemble(CFG, members=3, seed=2)
    assert ens.init_seeds == [member_seed(2, 3, i) for i in range(3)]
    # No member starts where a single model of a small training seed starts.
    assert min(ens.init_seeds) >= MEMBER_SEED_OFFSET
    weights = [torch.cat([p.flatten() for p in m.parameters()]) for m in ens.members]
    for i in range(3):
        for j in range(i):
            assert not torch.equal(weights[i], weights[j])
    # A member's weights depend on its seed alone, not on the global RNG or the others.
    torch.manual_seed(123)
    again = TransformerEnsemble(CFG, members=2, seed=2)
    torch.manual_seed(member_seed(2, 2, 0))
    alone = TransformerWorldModel(CFG)
    for a, b in zip(again.member(0).parameters(), alone.parameters(), strict=True):
        assert torch.equal(a, b)
    # Without a seed, the members' seeds come from the global RNG: torch.manual_seed decides.
    torch.manual_seed(0)
    first = TransformerEnsemble(CFG, members=2).init_seeds
    torch.manual_seed(0)
    assert TransformerEnsemble(CFG, members=2).init_seeds == first and first[0] != first[1]


def test_each_member_trains_on_its_own_bootstrap_resample_with_its_own_seed(monkeypatch, store_of):
    import tdm_mbrl.transformer_ensemble as module

    runs = []
    real = module.train_world_model

    def recording(model, data, cfg, val_data=None, logger=None, window_weights=None):
        runs.append((model, data, cfg, val_data, window_weights))
        return real(model, data, cfg, val_data, logger, window_weights=window_weights)

    monkeypatch.setattr(module, "train_world_model", recording)
    store = store_of()
    ens = TransformerEnsemble(CFG, members=3, seed=0)
    before = [m.state_dict()["head.weight"].clone() for m in ens.members]
    cfg = TrainConfig(**{**TRAIN.__dict__, "seed": 1})
    history = ens.fit(store, cfg)
    assert [r[2].seed for r in runs] == [member_seed(1, 3, i) for i in range(3)]
    train, val = runs[0][1], runs[0][3]
    assert all(r[1] is train and r[3] is val for r in runs)  # one split for every member
    # The MLP ensembles' draw: member i's counts from the generator seeded 1 * 3 + i.
    n = train.num_episodes
    draws = [torch.randint(n, (n,), generator=torch.Generator().manual_seed(1 * 3 + i))
             for i in range(3)]  # fmt: skip
    counts = torch.stack([torch.bincount(d, minlength=n) for d in draws]).float()
    torch.testing.assert_close(ens.bootstrap_counts(n, 1), counts)
    torch.testing.assert_close(MLPEnsemble.bootstrap_counts(ens, n, 1), counts)
    windows = train.sample_windows(6, 4, torch.Generator().manual_seed(0), keys=("episode",))
    ids = train._steps(train.starts, ("episode",)).get("episode").reshape(-1).long()
    position = {int(k): j for j, k in enumerate(ids)}
    for i, (model, *_, weights) in enumerate(runs):
        assert model is ens.member(i)  # the member itself, its steps weighed by the loss
        col = torch.tensor([position[int(k)] for k in windows["episode"].reshape(-1)])
        want = counts[i][col].view(6, 4, 1)
        torch.testing.assert_close(weights(windows), want)
    # Every member learned, and the history holds each member's run.
    for b, m in zip(before, ens.members, strict=True):
        assert not torch.equal(b, m.state_dict()["head.weight"])
    assert len(history["members"]) == 3 and history["train_loss"][-1][0] == 2
    assert history["val_loss"] and history["kept"] == "last"


def test_the_weighted_loss_is_the_members_resample_mean():
    member = TransformerWorldModel(CFG)
    randomize(member, 0)
    g = torch.Generator().manual_seed(0)
    batch = TensorDict(
        {
            "observation": torch.randn(4, 5, OBS, generator=g),
            "action": torch.randn(4, 5, ACT, generator=g),
            ("next", "observation"): torch.randn(4, 5, OBS, generator=g),
            MASK_KEY: torch.ones(4, 5, dtype=torch.bool),
        },
        batch_size=[4, 5],
    )
    w = torch.tensor([0.0, 2.0, 1.0, 3.0])[:, None, None].expand(4, 5, 1)  # per window
    batch["member_weight"] = w
    loss = WorldModelLoss(member)(batch)["loss_world_model"]
    n = member.normalizer
    target = n.norm_delta(batch["next", "observation"] - batch["observation"])
    per_step = ((member.predict_delta(batch["observation"], batch["action"]) - target) ** 2).mean(
        -1
    )
    want = (per_step * w[..., 0]).sum() / w.sum()
    torch.testing.assert_close(loss, want)
    # A window of an episode the resample left out (weight 0) teaches the member nothing.
    batch["member_weight"] = torch.zeros(4, 5, 1)
    batch["member_weight"][1:] = 1.0
    WorldModelLoss(member)(batch)["loss_world_model"].backward()
    grads = {k: p.grad.clone() for k, p in member.named_parameters()}
    member.zero_grad()
    WorldModelLoss(member)(batch[1:])["loss_world_model"].backward()
    for k, p in member.named_parameters():
        torch.testing.assert_close(grads[k], p.grad)
    # Per-step losses keep the single model's shape; weights of more members are refused.
    batch["member_weight"] = w
    per = WorldModelLoss(member, reduction="none")(batch)["loss_world_model"]
    torch.testing.assert_close(per, per_step * w[..., 0])
    batch["member_weight"] = w.expand(4, 5, 2)
    with pytest.raises(ValueError, match="of 2 members for a single model"):
        WorldModelLoss(member)(batch)


def test_predictions_and_member_rollouts_are_the_members():
    ens = ensemble()
    obs, act, mask = history()
    full_act = torch.cat([act, torch.randn(2, 1, ACT)], dim=1)
    got = ens.predict_next(obs, full_act, mask)
    want = torch.stack([m.predict_next(obs, full_act, mask) for m in ens.members]).mean(0)
    torch.testing.assert_close(got, want)
    actions = torch.randn(2, 4, 5, ACT)
    rollouts = ens.imagine_members(obs, act, actions, mask)  # (E, B, N, H, O)
    assert rollouts.shape == (3, 2, 4, 5, OBS)
    for i, m in enumerate(ens.members):
        torch.testing.assert_close(rollouts[i], m.imagine(obs, act, actions, mask))


@pytest.mark.parametrize("n", [2, 7])
def test_candidate_c_follows_member_c_mod_e(n):
    ens = ensemble()
    obs, act, mask = history()
    actions = torch.randn(2, n, 6, ACT)
    got = ens.imagine(obs, act, actions, mask)  # (B, N, H, O)
    assert got.shape == (2, n, 6, OBS)
    for c in range(n):
        own = ens.member(c % 3).imagine(obs, act, actions[:, c : c + 1], mask)
        torch.testing.assert_close(got[:, c : c + 1], own)
    # The generic re-encoding rollout of every member gives the same values.
    torch.testing.assert_close(ens.imagine(obs, act, actions, mask, reference=True), got)
    # (N, H, A) from one shared history: row c on member c % E.
    shared = ens.imagine(obs[:1], act[:1], actions[0], mask[:1])
    torch.testing.assert_close(shared, got[0])
    # (N, H, A) with one history per row: row c and its history on member c % E.
    pick, row_actions = [0, 1, 1, 0], torch.randn(4, 6, ACT)
    rows = ens.imagine(obs[pick], act[pick], row_actions, mask[pick])
    for c, b in enumerate(pick):
        one = slice(b, b + 1)
        own = ens.member(c % 3).imagine(obs[one], act[one], row_actions[c : c + 1], mask[one])
        torch.testing.assert_close(rows[c : c + 1], own)


def test_each_member_decodes_only_its_own_candidates(monkeypatch):
    ens = ensemble()
    seen = []
    for i, m in enumerate(ens.members):
        real = m._imagine

        def spy(obs, action, actions, mask, i=i, real=real):
            seen.append((i, tuple(actions.shape)))
            return real(obs, action, actions, mask)

        monkeypatch.setattr(m, "_imagine", spy)
    obs, act, mask = history()
    ens.imagine(obs, act, torch.randn(2, 8, 4, ACT), mask)
    assert seen == [(0, (2, 3, 4, ACT)), (1, (2, 3, 4, ACT)), (2, (2, 2, 4, ACT))]


def test_open_loop_scores_are_the_mean_of_the_members_rollouts():
    ens = ensemble(2)
    g = torch.Generator().manual_seed(3)
    test_td = TensorDict(
        {
            "observation": torch.randn(3, 12, OBS, generator=g),
            "action": torch.randn(3, 12, ACT, generator=g),
            ("next", "observation"): torch.randn(3, 12, OBS, generator=g),
        },
        batch_size=[3, 12],
    )
    pred = paper_protocol(ens, test_td)["pred"]
    members = [paper_protocol(m, test_td)["pred"] for m in ens.members]
    torch.testing.assert_close(
        torch.from_numpy(pred), torch.from_numpy((members[0] + members[1]) / 2)
    )
    # The k-step errors too: the same starts, the members' mean rollout.
    kw = {"max_horizon": 4, "valid_horizon_steps": 4, "num_starts": 6, "obs_var": torch.ones(OBS)}
    got = horizon_errors(ens, test_td, horizons=(1, 4), **kw)
    traj, step = got["starts"]
    length = CFG.context_length
    errs = []
    for t_i, s in zip(traj.tolist(), step.tolist(), strict=True):
        lo = max(0, s - length + 1)
        o, a = test_td["observation"][t_i : t_i + 1], test_td["action"][t_i : t_i + 1]
        rollouts = ens.imagine_members(o[:, lo : s + 1], a[:, lo:s], a[:, s : s + 4])
        true = test_td["next", "observation"][t_i, s : s + 4]
        errs.append(((rollouts.mean(0)[0] - true) ** 2).mean(-1))
    mse = torch.stack(errs).mean(0)
    assert got["mse_1"] == pytest.approx(float(mse[0]), rel=1e-4)
    assert got["mse_4"] == pytest.approx(float(mse[3]), rel=1e-4)


def test_save_load_round_trip(tmp_path):
    ens = ensemble(2)
    path = tmp_path / "ens.pt"
    ens.save(path, note="x")
    ckpt = load_checkpoint(path)  # weights_only
    assert ckpt["kind"] == "TransformerEnsemble"
    assert ckpt["config"] == {"members": 2, "model": ens.member(0).config_dict()}
    assert (
        TransformerEnsemble.from_config_dict(ens.config_dict()).config_dict() == ens.config_dict()
    )
    for loaded in (TransformerEnsemble.load(path), DynamicsModel.load(path)):
        assert isinstance(loaded, TransformerEnsemble) and loaded.checkpoint_extra == {"note": "x"}
        for k, v in ens.state_dict().items():
            assert torch.equal(loaded.state_dict()[k], v), k
        obs, act, mask = history()
        actions = torch.randn(2, 4, 3, ACT)
        torch.testing.assert_close(
            loaded.eval().imagine(obs, act, actions, mask), ens.imagine(obs, act, actions, mask)
        )
    with pytest.raises(ValueError, match="not TransformerWorldModel"):
        TransformerWorldModel.load(path)


def test_from_members_keeps_each_members_predictions():
    members = [TransformerWorldModel(CFG) for _ in range(2)]
    for i, m in enumerate(members):
        randomize(m, i)
    ens = TransformerEnsemble.from_members(members).eval()
    obs, act, mask = history()
    actions = torch.randn(2, 2, 3, ACT)
    for i, m in enumerate(members):
        torch.testing.assert_close(
            ens.imagine(obs, act, actions, mask)[:, i::2],
            m.eval().imagine(obs, act, actions[:, i::2], mask),
        )
    other = TransformerWorldModel(
        WorldModelConfig(OBS, ACT, context_length=4, n_layer=1, n_head=2, n_embd=16)
    )
    with pytest.raises(ValueError, match="one config"):
        TransformerEnsemble.from_members([members[0], other])


def test_train_or_load_reuses_the_ensemble(tmp_path, store_of):
    store = store_of(6, 8)

    def run(seed: int):
        ens = TransformerEnsemble(CFG, members=2, seed=seed)
        return train_or_load(ens, store, TRAIN, tmp_path, fit=TransformerEnsemble.fit, method="te")

    first, info = run(0)
    assert not info["reused"] and len(info["history"]["members"]) == 2
    again, info2 = run(0)
    assert info2["reused"] and info2["path"] == info["path"]
    assert isinstance(again, TransformerEnsemble)
    for k, v in first.state_dict().items():
        assert torch.equal(again.state_dict()[k], v)
    assert not run(1)[1]["reused"]  # other initial weights: another model


def test_planners_plan_through_it():
    from tdm_mbrl.controllers import MPPI
    from tdm_mbrl.envs import ModelBasedEnv

    env = ModelBasedEnv(ensemble(2), "Pendulum-v1", real_context=2)
    assert env.particles is None  # deterministic: one trajectory per candidate
    policy = MPPI(env, horizon=3, num_samples=8, temperature=0.2, noise_sigma=1.0)
    policy.reset()
    td = policy(TensorDict({"observation": torch.tensor([-1.0, 0.0, 0.0])}, batch_size=[]))
    assert td["action"].shape == (1,) and bool(td["action"].isfinite().all())


def test_clear_errors(store_of):
    with pytest.raises(ValueError, match="members >= 1"):
        TransformerEnsemble(CFG, members=0)
    with pytest.raises(ValueError, match="heads"):
        TransformerEnsemble(WorldModelConfig(OBS, ACT, n_layer=1, n_embd=16, reward=True), 2)
    with pytest.raises(ValueError, match="kstep=0"):
        TransformerEnsemble(CFG, 2).fit(store_of(), TrainConfig(kstep=2))
    with pytest.raises(IndexError):
        TransformerEnsemble(CFG, 2).member(2)


def test_a_saved_ensemble_loads_by_kind_without_importing_its_module(tmp_path, monkeypatch):
    # DynamicsModel.load finds the kind without the caller importing its module first: as in
    # a fresh process, neither the module nor its registered kind is there before the load.
    import sys

    import tdm_mbrl
    from tdm_mbrl import dynamics

    path = tmp_path / "ens.pt"
    cfg = WorldModelConfig(obs_dim=3, action_dim=1, n_layer=1, n_embd=16)
    TransformerEnsemble(cfg, 2, 0).save(path)
    # The import sets the package attribute too: restored with the module after the test.
    monkeypatch.setattr(
        tdm_mbrl, "transformer_ensemble", sys.modules["tdm_mbrl.transformer_ensemble"]
    )
    monkeypatch.delitem(sys.modules, "tdm_mbrl.transformer_ensemble")
    monkeypatch.delitem(dynamics._KINDS, "TransformerEnsemble")
    loaded = DynamicsModel.load(path)
    assert type(loaded).__name__ == "TransformerEnsemble" and loaded.num_members == 2
