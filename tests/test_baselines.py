from __future__ import annotations

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from tdm_mbrl.baselines import (
    ConstantModel,
    GaussianMLPDynamics,
    MLPDynamics,
    MLPEnsemble,
    ProbabilisticEnsemble,
    ZeroDeltaModel,
)
from tdm_mbrl.data import EpisodeStore
from tdm_mbrl.dynamics import CHECKPOINT_FORMAT, DynamicsModel, load_checkpoint
from tdm_mbrl.loss import WorldModelLoss
from tdm_mbrl.normalizer import Normalizer
from tdm_mbrl.train import TrainConfig, train_world_model


def linear_system(n: int = 24, t: int = 20, seed: int = 0) -> TensorDict:
    """x_{t+1} = A x_t + B u_t, a lightly damped rotation driven by random inputs."""
    g = torch.Generator().manual_seed(seed)
    a = torch.tensor([[0.98, 0.1], [-0.1, 0.98]])
    b = torch.tensor([[0.0], [0.2]])
    x = torch.randn(n, 2, generator=g)
    u = torch.rand(n, t, 1, generator=g) * 2 - 1
    xs = [x]
    for k in range(t):
        x = x @ a.T + u[:, k] @ b.T
        xs.append(x)
    xs = torch.stack(xs, dim=1)  # (N, T+1, 2)
    return TensorDict(
        {"observation": xs[:, :-1], "action": u, ("next", "observation"): xs[:, 1:]},
        batch_size=[n, t],
    )


def as_store(td: TensorDict) -> EpisodeStore:
    """The trajectories ``[N, T]`` of ``td`` as N episodes of an in-memory store."""
    n, t = td.batch_size
    steps = td.reshape(-1)
    steps["episode"] = torch.arange(n).repeat_interleave(t)
    store = EpisodeStore.in_memory(obs_dim=td["observation"].shape[-1], action_dim=1)
    store.extend(steps)
    return store


def one_step_mse(model, td: TensorDict) -> float:
    with torch.no_grad():
        pred = model.predict_next(td["observation"], td["action"])
    return float(((pred - td["next", "observation"]) ** 2).mean())


def test_constant_model_fit_ignores_padding():
    td = linear_system(n=4, t=6)
    td["collector", "mask"] = torch.ones(4, 6, dtype=torch.bool)
    td["collector", "mask"][:, 4:] = False
    td["observation"][:, 4:] = 1e3
    model = ConstantModel.fit(td)
    expected = td["observation"][:, :4].reshape(-1, 2).mean(0)
    torch.testing.assert_close(model.obs_mean, expected)
    out = model.imagine(td["observation"][:1, :1], td["action"][:1, :0], torch.zeros(5, 7, 1))
    assert out.shape == (5, 7, 2) and torch.equal(out[3, 2], expected)


def test_zero_delta_persists_current_observation():
    model = ZeroDeltaModel(2, 1)
    obs = torch.randn(3, 4, 2)
    out = model.imagine(obs, torch.randn(3, 3, 1), torch.randn(3, 6, 1))
    assert torch.equal(out, obs[:, -1:].expand(3, 6, 2))
    with pytest.raises(ValueError, match="last dimension"):
        model.predict_next(torch.zeros(1, 1, 3), torch.zeros(1, 1, 1))


def test_mlp_trains_on_linear_system():
    torch.manual_seed(0)
    train, val = linear_system(seed=0), linear_system(n=8, seed=1)
    model = MLPDynamics(2, 1, hidden=64, layers=2)
    before = one_step_mse(model, val)
    cfg = TrainConfig(
        steps=150, batch_size=128, lr=3e-3, warmup_steps=20, val_every=50, progress=False
    )
    hist = train_world_model(model, as_store(train), cfg, val_data=as_store(val))
    after = one_step_mse(model, val)
    assert hist["val_loss"][-1][1] < 0.2 * hist["val_loss"][0][1]
    assert after < 0.05 * before
    # Better than persistence at one step, and the KV-free imagine matches predict_next.
    assert after < 0.2 * one_step_mse(ZeroDeltaModel(2, 1), val)
    x0, acts = val["observation"][:, :1], val["action"]
    rolled = model.imagine(x0, acts[:, :0], acts[:, :5])
    manual = x0
    for k in range(5):
        manual = torch.cat([manual, model.predict_next(manual[:, -1:], acts[:, k : k + 1])], 1)
    torch.testing.assert_close(rolled, manual[:, 1:])


def test_mlp_uses_normalizer_and_optimizer_groups():
    td = linear_system(n=4)
    norm = Normalizer.fit(td)
    model = MLPDynamics(2, 1, hidden=16, layers=1, normalizer=norm)
    delta = model.predict_delta(td["observation"], td["action"])
    expected = td["observation"] + norm.denorm_delta(delta)
    torch.testing.assert_close(model.predict_next(td["observation"], td["action"]), expected)
    opt = model.configure_optimizers(0.1, 1e-3, (0.9, 0.95), "cpu")
    decay, no_decay = opt.param_groups
    assert decay["weight_decay"] == 0.1 and all(p.dim() == 2 for p in decay["params"])
    assert no_decay["weight_decay"] == 0.0 and all(p.dim() == 1 for p in no_decay["params"])
    n_params = sum(p.numel() for p in model.parameters())
    assert sum(p.numel() for g in opt.param_groups for p in g["params"]) == n_params


def test_mlp_save_load_roundtrip(tmp_path):
    td = linear_system(n=4)
    model = MLPDynamics(2, 1, hidden=16, layers=2, normalizer=Normalizer.fit(td))
    model.save(tmp_path / "mlp.pt", step=3)
    loaded = MLPDynamics.load(tmp_path / "mlp.pt")
    torch.testing.assert_close(
        loaded.predict_next(td["observation"], td["action"]),
        model.predict_next(td["observation"], td["action"]),
    )
    assert loaded.checkpoint_extra == {"step": 3}
    assert load_checkpoint(tmp_path / "mlp.pt")["config"] == model.config_dict()
    torch.save({"weights": torch.zeros(2)}, tmp_path / "bad.pt")  # a foreign torch file
    with pytest.raises(ValueError, match=f"is not a {CHECKPOINT_FORMAT} checkpoint"):
        MLPDynamics.load(tmp_path / "bad.pt")
    ckpt = load_checkpoint(tmp_path / "mlp.pt")
    ckpt["config"]["width"] = 3
    torch.save(ckpt, tmp_path / "odd.pt")
    with pytest.raises(ValueError, match="config does not fit MLPDynamics"):
        DynamicsModel.load(tmp_path / "odd.pt")
    (tmp_path / "truncated.pt").write_bytes((tmp_path / "mlp.pt").read_bytes()[:100])
    with pytest.raises(ValueError, match="truncated"):
        MLPDynamics.load(tmp_path / "truncated.pt")


def test_control_models_round_trip_through_the_base_class(tmp_path):
    td = linear_system(n=4)
    for model in (ConstantModel.fit(td), ZeroDeltaModel(2, 1)):
        path = tmp_path / f"{type(model).__name__}.pt"
        model.save(path)
        loaded = DynamicsModel.load(path)
        assert type(loaded) is type(model) and loaded.checkpoint_extra == {}
        torch.testing.assert_close(
            loaded.predict_next(td["observation"], td["action"]),
            model.predict_next(td["observation"], td["action"]),
        )


def test_ensemble_mean_and_fit(tmp_path):
    torch.manual_seed(0)
    td = linear_system(n=12)
    ens = MLPEnsemble(members=2, obs_dim=2, action_dim=1, hidden=16, layers=1)
    obs, act = td["observation"][:2], td["action"][:2]
    mean = (ens.member(0).predict_next(obs, act) + ens.member(1).predict_next(obs, act)) / 2
    torch.testing.assert_close(ens.predict_next(obs, act), mean)
    cfg = TrainConfig(
        steps=20, batch_size=32, val_every=20, progress=False, checkpoint_dir=str(tmp_path)
    )
    history = ens.fit(as_store(td), cfg)
    # One model, one run: one history and one checkpoint folder for all members.
    assert history["steps"] == 20 and (tmp_path / "best.pt").exists()
    # Bootstrap resamples and initial weights differ, so the members differ.
    p0, p1 = ens.predict_delta(obs, act)
    assert not torch.allclose(p0, p1)
    assert ens.imagine(obs[:1, :1], act[:1, :0], act[:, :4]).shape == (2, 4, 2)


def test_ensemble_save_load_roundtrip_and_wrong_kind(tmp_path):
    torch.manual_seed(0)
    td = linear_system(n=12)
    ens = MLPEnsemble(members=3, obs_dim=2, action_dim=1, hidden=16, layers=1)
    ens.fit(as_store(td), TrainConfig(steps=5, batch_size=16, val_every=5, progress=False))
    ens.save(tmp_path / "ens.pt", note="x")
    back = MLPEnsemble.load(tmp_path / "ens.pt")
    obs, act = td["observation"][:2], td["action"][:2]
    torch.testing.assert_close(back.predict_next(obs, act), ens.predict_next(obs, act))
    assert back.num_members == 3 and back.checkpoint_extra == {"note": "x"}
    assert load_checkpoint(tmp_path / "ens.pt")["config"] == {
        "members": 3,
        "obs_dim": 2,
        "action_dim": 1,
        "hidden": 16,
        "layers": 1,
    }
    # The members' shared normalizer travels with the ensemble.
    torch.testing.assert_close(ens.normalizer.delta_std, back.normalizer.delta_std)
    assert not torch.allclose(back.normalizer.delta_std, torch.ones(2))
    loaded = DynamicsModel.load(tmp_path / "ens.pt")
    assert type(loaded) is MLPEnsemble
    torch.testing.assert_close(loaded.predict_next(obs, act), ens.predict_next(obs, act))
    MLPDynamics(2, 1, hidden=8, layers=1).save(tmp_path / "mlp.pt")
    with pytest.raises(ValueError, match="kind MLPDynamics, not MLPEnsemble"):
        MLPEnsemble.load(tmp_path / "mlp.pt")
    with pytest.raises(ValueError, match="kind MLPEnsemble, not MLPDynamics"):
        MLPDynamics.load(tmp_path / "ens.pt")


def noisy_linear_system(n: int = 48, t: int = 20, sigma: float = 0.05, seed: int = 0):
    """:func:`linear_system` with additive Gaussian process noise of std ``sigma``."""
    g = torch.Generator().manual_seed(seed)
    a = torch.tensor([[0.98, 0.1], [-0.1, 0.98]])
    x = torch.randn(n, 2, generator=g)
    u = torch.rand(n, t, 1, generator=g) * 2 - 1
    xs = [x]
    for k in range(t):
        x = x @ a.T + u[:, k] * torch.tensor([0.0, 0.2]) + sigma * torch.randn(n, 2, generator=g)
        xs.append(x)
    xs = torch.stack(xs, dim=1)
    return TensorDict(
        {"observation": xs[:, :-1], "action": u, ("next", "observation"): xs[:, 1:]},
        batch_size=[n, t],
    )


@pytest.mark.slow  # a learning or benchmark run: the default suite keeps to 90 s
def test_gaussian_member_learns_the_noise_it_is_trained_on():
    torch.manual_seed(0)
    sigma = 0.05
    store = as_store(noisy_linear_system(sigma=sigma))
    m = GaussianMLPDynamics(2, 1, hidden=64, layers=2)
    cfg = TrainConfig(steps=600, batch_size=256, lr=3e-3, loss="gaussian_nll", progress=False)
    train_world_model(m, store, cfg)
    td = noisy_linear_system(n=8, sigma=sigma, seed=1)
    with torch.no_grad():
        mean, logvar = m.predict_delta_dist(td["observation"], td["action"])
    std = (0.5 * logvar).exp() * m.normalizer.delta_std  # in the data's units
    assert 0.7 * sigma < std.mean().item() < 1.4 * sigma
    # The mean is still the dynamics: its error is about the noise, not the signal.
    err = m.predict_next(td["observation"], td["action"]) - td["next", "observation"]
    assert err.pow(2).mean().sqrt().item() < 1.5 * sigma


def test_gaussian_log_variance_stays_within_its_bounds():
    m = GaussianMLPDynamics(2, 1, hidden=8, layers=1)
    with torch.no_grad():
        m.net[-1].bias.fill_(1e3)  # a raw log-variance far above the upper bound
        _, hi = m.predict_delta_dist(torch.zeros(1, 1, 2), torch.zeros(1, 1, 1))
        m.net[-1].bias.fill_(-1e3)
        _, lo = m.predict_delta_dist(torch.zeros(1, 1, 2), torch.zeros(1, 1, 1))
    # PETS's soft clamp: the bounds are reached, and passed by less than 1e-3.
    assert (hi - m.max_logvar).abs().max() < 1e-3
    assert (lo - m.min_logvar).abs().max() < 1e-3


def test_gaussian_nll_loss_is_the_likelihood_plus_the_bounds_penalty():
    torch.manual_seed(0)
    td = linear_system(n=4, t=6)
    m = GaussianMLPDynamics(2, 1, hidden=8, layers=1)
    out = WorldModelLoss(m, loss="gaussian_nll")(td)
    mean, logvar = m.predict_delta_dist(td["observation"], td["action"])
    target = m.normalizer.norm_delta(td["next", "observation"] - td["observation"])
    nll = 0.5 * ((mean - target) ** 2 * (-logvar).exp() + logvar)
    torch.testing.assert_close(out["loss_world_model"], nll.mean())
    penalty = 0.01 * (m.max_logvar.sum() - m.min_logvar.sum())
    torch.testing.assert_close(out["loss_var_bounds"], penalty)
    with pytest.raises(ValueError, match="predict_delta_dist"):
        WorldModelLoss(MLPDynamics(2, 1, hidden=8, layers=1), loss="gaussian_nll")


def test_pets_propagation_mean_and_trajectory_sampling():
    torch.manual_seed(0)
    ens = ProbabilisticEnsemble(members=3, obs_dim=2, action_dim=1, hidden=8, layers=1)
    with torch.no_grad():  # near-deterministic members: noise std ~ e^-10
        ens.min_logvar.fill_(-20.0)
        ens.max_logvar.fill_(-19.9)
    obs, act = torch.randn(2, 1, 2), torch.zeros(2, 0, 1)
    cands = torch.rand(2, 7, 5, 1) * 2 - 1  # (B, N, H, A)

    def mean_rollout(member, x, actions):  # member's own mean rollout, (B, N, H, O)
        x, out = x[:, None].expand(-1, actions.shape[1], -1), []
        for k in range(actions.shape[2]):
            x = member.predict_next(x, actions[:, :, k])
            out.append(x)
        return torch.stack(out, dim=2)

    members = [ens.member(i) for i in range(3)]
    own = torch.stack([mean_rollout(m, obs[:, -1], cands) for m in members])  # (E, B, N, H, O)
    torch.testing.assert_close(ens.imagine(obs, act, cands), own.mean(0))
    ens.propagation = "ts"
    ts = ens.imagine(obs, act, cands)
    for n in range(7):  # particle n follows member n % 3 for the whole horizon
        torch.testing.assert_close(ts[:, n], own[n % 3, :, n], atol=1e-3, rtol=0)
    # With the learned spread, particles of one member and one action sequence differ.
    ens.max_logvar.data[0].fill_(0.0)
    ens.min_logvar.data[0].fill_(-0.1)
    same = cands[:, :1].expand(-1, 6, -1, -1)
    draws = ens.imagine(obs, act, same)[:, 0::3]
    assert not torch.allclose(draws[:, 0], draws[:, 1])
    with pytest.raises(ValueError, match="propagation"):
        ens.propagation = "expectation"


def test_pets_ensemble_fits_on_the_likelihood_and_round_trips(tmp_path):
    torch.manual_seed(0)
    store = as_store(noisy_linear_system(n=12))
    ens = ProbabilisticEnsemble(members=2, obs_dim=2, action_dim=1, hidden=16, layers=1)
    with pytest.raises(ValueError, match="gaussian_nll"):
        ens.fit(store, TrainConfig(steps=2, progress=False))
    cfg = TrainConfig(steps=20, batch_size=32, val_every=20, loss="gaussian_nll", progress=False)
    ens.fit(store, cfg)
    ens.propagation = "ts"
    ens.save(tmp_path / "pets.pt")
    back = DynamicsModel.load(tmp_path / "pets.pt")
    assert type(back) is ProbabilisticEnsemble and back.propagation == "ts"
    assert isinstance(back.member(0), GaussianMLPDynamics)
    td = linear_system(n=2)
    torch.testing.assert_close(
        back.predict_next(td["observation"], td["action"]),
        ens.predict_next(td["observation"], td["action"]),
    )


def test_ensembles_of_two_training_seeds_share_no_member_seed(monkeypatch):
    import tdm_mbrl.baselines

    runs = []

    def record(model, data, cfg, val_data=None, logger=None, window_weights=None):
        runs.append((data, window_weights))
        return {}

    monkeypatch.setattr(tdm_mbrl.baselines, "train_world_model", record)
    store = as_store(linear_system(n=12))
    for seed in (0, 1):
        ens = MLPEnsemble(members=3, obs_dim=2, action_dim=1, hidden=8, layers=1)
        ens.fit(store, TrainConfig(steps=1, seed=seed, progress=False))
        # Member i of training seed s draws its bootstrap of the training split with
        # s * members + i, and the training windows carry those counts as its weights.
        data, weights = runs[-1]
        n = data.num_episodes
        ids = data.episodes()["episode"][:, :1]  # (n, 1): the episode ids windows carry
        got = weights(TensorDict({"episode": ids}, batch_size=[n, 1]))[:, 0]  # (n, E)
        for i in range(3):
            g = torch.Generator().manual_seed(seed * 3 + i)
            want = torch.bincount(torch.randint(n, (n,), generator=g), minlength=n)
            torch.testing.assert_close(got[:, i], want.float())


def test_mppi_plans_through_pets_with_trajectory_sampling():
    from tdm_mbrl.controllers import MPPI, run_closed_loop
    from tdm_mbrl.envs import ModelBasedEnv

    torch.manual_seed(0)
    ens = ProbabilisticEnsemble(members=3, obs_dim=3, action_dim=1, hidden=16, layers=1)
    ens.propagation = "ts"
    env = ModelBasedEnv(ens.eval(), "Pendulum-v1", batch_size=[2])
    policy = MPPI(env, horizon=4, num_samples=12)
    res = run_closed_loop("Pendulum-v1", policy, [0, 1], max_steps=5, num_envs=2, progress=False)
    actions = res.episodes["action"]
    assert actions.shape == (10, 1) and bool((actions.abs() <= 2.0).all())


@pytest.fixture
def one_thread():
    """Planning tests run on one thread (as the planners' benchmarks do): tiny matmuls on two
    threads of a busy machine are slower, not faster."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def random_pets(members: int = 3) -> ProbabilisticEnsemble:
    """A random PETS ensemble that plans by trajectory sampling, with a wide spread (noise
    matters)."""
    torch.manual_seed(0)
    ens = ProbabilisticEnsemble(members=members, obs_dim=3, action_dim=1, hidden=16, layers=1)
    with torch.no_grad():
        ens.max_logvar.fill_(0.5)
        ens.min_logvar.fill_(0.4)
    ens.propagation = "ts"
    return ens.eval()


def pets_mppi(ens: ProbabilisticEnsemble, **settings):
    from tdm_mbrl.controllers import MPPI
    from tdm_mbrl.envs import ModelBasedEnv

    return MPPI(ModelBasedEnv(ens, "Pendulum-v1"), horizon=5, num_samples=16, **settings)


@pytest.mark.usefixtures("one_thread")
def test_mppi_through_pets_depends_on_the_planner_seeds_not_the_global_seed():
    ens = random_pets()
    obs = np.array([[-1.0, 0.0, 0.0], [0.0, 1.0, 0.5]], dtype=np.float32)
    runs = []
    for global_seed in (1, 2):
        torch.manual_seed(global_seed)
        policy = pets_mppi(ens)
        policy.reset(seeds=[3, 4])
        runs.append(np.stack([policy.act(obs) for _ in range(3)]))  # (3 steps, 2 envs, 1)
    np.testing.assert_array_equal(runs[0], runs[1])
    # The planner seeds do matter: other seeds plan otherwise.
    policy = pets_mppi(ens)
    policy.reset(seeds=[5, 6])
    assert np.abs(np.stack([policy.act(obs) for _ in range(3)]) - runs[0]).max() > 1e-3


@pytest.mark.usefixtures("one_thread")
def test_batched_mppi_through_pets_gives_each_env_its_own_plan():
    ens = random_pets()
    obs = np.array([[-1.0, 0.0, 0.0], [0.0, 1.0, 0.5], [0.6, -0.8, -1.0]], dtype=np.float32)
    batched = pets_mppi(ens)
    batched.reset(seeds=[7, 8, 9])
    together = np.stack([batched.act(obs) for _ in range(3)])  # (3 steps, 3 envs, 1)
    for k, seed in enumerate([7, 8, 9]):
        torch.manual_seed(100 + k)  # the global stream must not matter either
        alone = pets_mppi(ens, seed=seed)
        one = np.stack([alone.act(obs[k]) for _ in range(3)])  # (3 steps, 1)
        np.testing.assert_allclose(together[:, k], one, atol=1e-5, rtol=0)


@pytest.mark.usefixtures("one_thread")
def test_planner_scores_a_candidate_by_the_mean_return_of_its_particles():
    # Acrobot: a known reward and a termination, so the absorbing end is per particle.
    from tdm_mbrl.controllers import MPPI
    from tdm_mbrl.envs import ModelBasedEnv

    torch.manual_seed(0)
    ens = ProbabilisticEnsemble(members=2, obs_dim=6, action_dim=3, hidden=8, layers=1,
                                propagation="ts", particles=4)  # fmt: skip
    with torch.no_grad():  # a wide spread: particles end at different steps
        ens.max_logvar.fill_(1.1)
        ens.min_logvar.fill_(1.0)
    members = [ens.member(i) for i in range(2)]
    env = ModelBasedEnv(ens.eval(), "Acrobot-v1")
    task, n, p, h = env.task, 3, 4, 5
    x0 = torch.tensor([1.0, 0.0, 1.0, 0.0, 0.0, 0.0])
    state = env.reset(TensorDict({"observation": x0}, []))
    actions = torch.nn.functional.one_hot(torch.randint(3, (n, h)), 3).float()  # (N, H, A)
    assert env.particles == p
    imagined = env.imagine(state, actions, generator=torch.Generator().manual_seed(1))
    assert imagined.batch_size == (n, p, h)  # every particle's own trajectory
    # By hand: particle p follows member p % 2 for the whole horizon, drawing its noise in
    # order (N, P, H, O) from the generator; the reward is scored on its own trajectory and
    # ends (terminal_reward) after its own termination.
    noise = torch.randn((n, p, h, 6), generator=torch.Generator().manual_seed(1))
    returns, ended = torch.zeros(n, p), []
    with torch.no_grad():
        for i in range(n):
            for j in range(p):
                member, x, done, total = members[j % 2], x0, False, 0.0
                for k in range(h):
                    mean, logvar = member.predict_delta_dist(x, actions[i, k])
                    nxt = x + member.normalizer.denorm_delta(
                        mean + (0.5 * logvar).exp() * noise[i, j, k]
                    )
                    got = imagined["next", "observation"][i, j, k]
                    torch.testing.assert_close(got, nxt, atol=1e-5, rtol=1e-5)
                    reward = float(task.reward_fn(x, actions[i, k], nxt))
                    total += task.terminal_reward if done else reward
                    done = done or bool(task.termination_fn(x, actions[i, k], nxt))
                    x = nxt
                returns[i, j] = total
                ended.append(done)
    torch.testing.assert_close(imagined["next", "reward"].sum(dim=(-2, -1)), returns)
    assert any(ended) and not all(ended)  # some particles terminate, some do not
    assert bool((returns.std(dim=1) > 0).any())  # the particles of a candidate differ
    # The planner's objective: one score per candidate, the mean over its particles.
    policy = MPPI(env, horizon=h, num_samples=n)
    score = policy.objective(state, actions, generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(score, returns.mean(dim=1))


def test_pets_checkpoint_keeps_propagation_and_particles(tmp_path):
    ens = ProbabilisticEnsemble(members=2, obs_dim=2, action_dim=1, hidden=8, layers=1,
                                propagation="ts", particles=7)  # fmt: skip
    assert ens.config_dict()["particles"] == 7
    ens.save(tmp_path / "pets.pt")
    back = DynamicsModel.load(tmp_path / "pets.pt")
    assert (back.particles, back.propagation) == (7, "ts")
    with pytest.raises(ValueError, match="particles"):
        ProbabilisticEnsemble(members=2, obs_dim=2, action_dim=1, particles=0)


def test_mbrl_lib_preset_is_its_gaussian_mlp_ensemble_and_training():
    from tdm_mbrl.train import MBRL_LIB_PETS, TrainConfig, lr_at

    ens = ProbabilisticEnsemble.mbrl_lib(3, 1)
    assert (ens.num_members, ens.hidden, ens.layers) == (7, 200, 4)
    assert sum(isinstance(m, torch.nn.SiLU) for m in ens.net) == 4
    assert bool((ens.min_logvar == -10.0).all()) and bool((ens.max_logvar == 0.5).all())
    assert ens.var_bounds_penalty().item() == pytest.approx(0.01 * 7 * 3 * 10.5)
    assert ProbabilisticEnsemble.mbrl_lib(3, 1, members=2).num_members == 2
    for setting, own in MBRL_LIB_PETS.items():
        cfg = TrainConfig.mbrl_lib_pets(setting, steps=100)
        assert (cfg.lr, cfg.weight_decay, cfg.batch_size) == (
            own["lr"], own["weight_decay"], own["batch_size"]
        )  # fmt: skip
        assert cfg.loss == "gaussian_nll" and cfg.window == 1 and cfg.grad_clip == 0.0
        assert lr_at(0, cfg) == lr_at(99, cfg) == cfg.lr  # constant, as Adam's in mbrl-lib
        assert cfg.keep == "best" and cfg.patience is not None
    # Overriding the lr alone keeps the schedule constant: the floor follows the new peak
    # (it stayed at the preset's 7.5e-4, so a lower lr climbed back to 7.5e-4).
    tuned = TrainConfig.mbrl_lib_pets("cartpole", lr=2.5e-4, steps=100)
    assert lr_at(0, tuned) == lr_at(50, tuned) == lr_at(99, tuned) == 2.5e-4
    decayed = TrainConfig.mbrl_lib_pets("cartpole", lr=2.5e-4, min_lr=1e-5, steps=100)
    assert lr_at(100, decayed) == pytest.approx(1e-5)
    with pytest.raises(ValueError, match="known: cartpole"):
        TrainConfig.mbrl_lib_pets("hopper")
