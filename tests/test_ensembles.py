"""The vectorized ensembles: one batched forward equals a loop of standalone members, one
backward gives each member the gradient of its own bootstrap-weighted loss, and a checkpoint
of the per-member layout is refused."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from tdm_mbrl.baselines import (
    EnsembleLinear,
    GaussianMLPDynamics,
    MLPDynamics,
    MLPEnsemble,
    ProbabilisticEnsemble,
)
from tdm_mbrl.data import MASK_KEY
from tdm_mbrl.dynamics import DynamicsModel, load_checkpoint
from tdm_mbrl.loss import WorldModelLoss
from tdm_mbrl.train import TrainConfig

OBS, ACT = 3, 2
ENSEMBLES = (MLPEnsemble, ProbabilisticEnsemble)


def randomize(norm, seed: int) -> None:
    """Statistics far from the identity, so that every path through them is exercised."""
    g = torch.Generator().manual_seed(seed)
    for name in ("obs", "act", "delta"):
        mean, std = getattr(norm, f"{name}_mean"), getattr(norm, f"{name}_std")
        mean.copy_(torch.randn(mean.shape, generator=g))
        std.copy_(torch.rand(std.shape, generator=g) + 0.5)


def ensemble(cls, members: int = 3, **kw) -> MLPEnsemble:
    torch.manual_seed(0)
    ens = cls(members=members, obs_dim=OBS, action_dim=ACT, hidden=8, layers=2, **kw)
    randomize(ens.normalizer, 1)
    if cls is ProbabilisticEnsemble:
        with torch.no_grad():  # a wide spread per member, so the noise matters
            ens.max_logvar.copy_(torch.rand(members, OBS) * 0.5)
            ens.min_logvar.copy_(ens.max_logvar - 1.0)
    return ens


def mean_rollout(model, x0, actions):
    """``model``'s own mean rollout from ``x0 (B, O)`` over ``actions (B, N, H, A)``."""
    x, out = x0[:, None].expand(-1, actions.shape[1], -1), []
    for k in range(actions.shape[2]):
        x = model.predict_next(x, actions[:, :, k])
        out.append(x)
    return torch.stack(out, dim=2)


@pytest.mark.parametrize("cls", ENSEMBLES)
def test_one_batched_forward_equals_a_loop_of_standalone_members(cls):
    ens = ensemble(cls)
    members = [ens.member(i) for i in range(3)]
    assert type(members[0]) is cls.member_class
    obs, act = torch.randn(2, 4, OBS), torch.randn(2, 4, ACT)
    loop = torch.stack([m.predict_delta(obs, act) for m in members])  # (E, B, T, O)
    torch.testing.assert_close(ens.predict_delta(obs, act), loop)
    loop_next = torch.stack([m.predict_next(obs, act) for m in members]).mean(0)
    torch.testing.assert_close(ens.predict_next(obs, act), loop_next)
    if cls is ProbabilisticEnsemble:
        mean, logvar = ens.predict_delta_dist(obs, act)
        for i, m in enumerate(members):
            m_mean, m_logvar = m.predict_delta_dist(obs, act)
            torch.testing.assert_close(mean[i], m_mean)
            torch.testing.assert_close(logvar[i], m_logvar)
        penalty = sum(m.var_bounds_penalty() for m in members)
        torch.testing.assert_close(ens.var_bounds_penalty(), penalty)
    # "mean" propagation: every member rolls out its own mean, then the rollouts are averaged.
    hist, cands = torch.randn(2, 1, OBS), torch.rand(2, 5, 4, ACT) * 2 - 1  # (B, N, H, A)
    own = torch.stack([mean_rollout(m, hist[:, -1], cands) for m in members])
    torch.testing.assert_close(ens.imagine(hist, torch.zeros(2, 0, ACT), cands), own.mean(0))


@pytest.mark.parametrize("particles", [5, 2, 6])  # padded slots, fewer than E, a multiple
def test_trajectory_sampling_equals_a_loop_over_particles(particles):
    ens = ensemble(ProbabilisticEnsemble, propagation="ts", particles=particles)
    members = [ens.member(i) for i in range(3)]
    hist = torch.randn(2, 1, OBS)
    cands = torch.rand(2, 4, 3, ACT) * 2 - 1  # (B, N, H, A)
    seeds = (7, 8)
    got = ens.imagine_particles(
        hist,
        torch.zeros(2, 0, ACT),
        cands,
        generator=[torch.Generator().manual_seed(s) for s in seeds],
    )  # (B, N, P, H, O)
    assert got.shape == (2, 4, particles, 3, OBS)
    for b, seed in enumerate(seeds):  # history b's noise (N, P, H, O) from generator b
        noise = torch.randn((4, particles, 3, OBS), generator=torch.Generator().manual_seed(seed))
        for n in range(4):
            for p in range(particles):  # particle p on member p % E for the whole horizon
                x = hist[b, -1]
                for k in range(3):
                    x = members[p % 3].sample_next(x, cands[b, n, k], noise=noise[n, p, k])
                    torch.testing.assert_close(got[b, n, p, k], x)
    # imagine() itself: one particle per row, row n on member n % E, global-RNG noise.
    torch.manual_seed(3)
    rows = ens.imagine(hist[:1], torch.zeros(1, 0, ACT), cands[0])  # (N, H, O)
    torch.manual_seed(3)
    noise = torch.randn(1, 4, 3, OBS)[0]
    for n in range(4):
        x = hist[0, -1]
        for k in range(3):
            x = members[n % 3].sample_next(x, cands[0, n, k], noise=noise[n, k])
            torch.testing.assert_close(rows[n, k], x)


def windows(n_episodes: int = 4, b: int = 12, t: int = 5, seed: int = 0) -> TensorDict:
    """A batch of windows ``[B, T]`` from random episodes, some left-padded."""
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(b, t, OBS, generator=g)
    mask = torch.ones(b, t, dtype=torch.bool)
    mask[:3, :2] = False
    episode = torch.randint(n_episodes, (b, 1), generator=g).expand(b, t)
    return TensorDict(
        {
            "observation": obs,
            "action": torch.randn(b, t, ACT, generator=g),
            ("next", "observation"): obs + 0.1 * torch.randn(b, t, OBS, generator=g),
            "episode": episode,
            MASK_KEY: mask,
        },
        batch_size=[b, t],
    )


def member_grads(model, e: int | None = None) -> dict[str, torch.Tensor]:
    """``name -> grad`` of a standalone member, or of member ``e`` of an ensemble (as
    ``nn.Linear`` lays it out)."""
    out = {}
    for name, p in model.named_parameters():
        g = p.grad if e is None else p.grad[e]
        out[name] = g.T if e is not None and name.endswith("weight") else g
    return out


@pytest.mark.parametrize("cls", ENSEMBLES)
def test_one_backward_gives_each_member_its_own_bootstrap_weighted_gradient(cls):
    ens = ensemble(cls)
    loss_name = "gaussian_nll" if cls is ProbabilisticEnsemble else "mse"
    batch = windows()
    counts = ens.bootstrap_counts(4, seed=2)  # (E, n) episodes drawn by each member
    assert bool((counts == 0).any())  # some episode is left out by some member
    batch["member_weight"] = counts.T[batch["episode"]]  # (B, T, E)
    out = WorldModelLoss(ens, loss=loss_name)(batch)
    sum(v for k, v in out.items() if k.startswith("loss_")).backward()

    def target_of(m):
        return m.normalizer.norm_delta(batch["next", "observation"] - batch["observation"])

    for e in range(3):
        m = ens.member(e)  # the same weights, trained alone on its weighted loss
        target = target_of(m)
        if cls is ProbabilisticEnsemble:
            mean, logvar = m.predict_delta_dist(batch["observation"], batch["action"])
            per_step = (0.5 * ((mean - target) ** 2 * (-logvar).exp() + logvar)).mean(-1)
        else:
            pred = m.predict_delta(batch["observation"], batch["action"])
            per_step = ((pred - target) ** 2).mean(-1)  # (B, T)
        w = counts[e][batch["episode"]] * batch[MASK_KEY]  # its resample's weight per step
        loss = (per_step * w).sum() / w.sum()
        if cls is ProbabilisticEnsemble:
            loss = loss + m.var_bounds_penalty()
        loss.backward()
        want, got = member_grads(m), member_grads(ens, e)
        assert set(want) == set(got)
        for name in want:
            torch.testing.assert_close(got[name], want[name], msg=f"member {e}: {name}")


def test_a_member_never_learns_from_an_episode_its_resample_left_out():
    ens = ensemble(MLPEnsemble)
    batch = windows()
    batch["episode"] = torch.zeros_like(batch["episode"])  # every window from episode 0
    counts = torch.tensor([[0.0, 2.0], [1.0, 1.0], [3.0, 0.0]])  # member 0 lacks episode 0
    batch["member_weight"] = counts.T[batch["episode"]]
    WorldModelLoss(ens)(batch)["loss_world_model"].backward()
    for p in ens.parameters():
        assert bool((p.grad[0] == 0).all()) and bool((p.grad[1:] != 0).any())


def test_each_member_is_clipped_on_its_own():
    ens = ensemble(ProbabilisticEnsemble)
    WorldModelLoss(ens, loss="gaussian_nll")(windows())["loss_world_model"].backward()
    members = [ens.member(e) for e in range(3)]
    for e, m in enumerate(members):
        for name, p in m.named_parameters():
            p.grad = member_grads(ens, e)[name].clone()
    norms = [torch.linalg.vector_norm(torch.stack([p.grad.norm() for p in m.parameters()]))
             for m in members]  # fmt: skip
    limit = float(min(norms) + max(norms)) / 2  # clips the largest member, not the smallest
    assert float(min(norms)) < limit < float(max(norms))
    ens.clip_grad_norm_(limit)
    for e, m in enumerate(members):
        torch.nn.utils.clip_grad_norm_(m.parameters(), limit)
        got = member_grads(ens, e)
        for name, p in m.named_parameters():
            torch.testing.assert_close(got[name], p.grad)
        after = torch.linalg.vector_norm(torch.stack([g.norm() for g in got.values()]))
        if norms[e] > limit:  # clipping engaged: the member's norm is now the limit
            torch.testing.assert_close(after, torch.tensor(limit), rtol=1e-4, atol=0)
        else:  # untouched: a member is clipped by its own norm, not the ensemble's
            torch.testing.assert_close(after, norms[e])


@pytest.fixture
def store_of(random_store):
    """``store_of(n=8, t=6)``: noise episodes of this file's dimensions."""
    return lambda n=8, t=6: random_store(n, t, OBS, ACT)


def test_members_differ_by_their_bootstrap_and_training_seed(store_of):
    store = store_of()
    cfg = TrainConfig(steps=3, batch_size=8, val_every=3, warmup_steps=1, progress=False)
    one = MLPDynamics(OBS, ACT, hidden=8, layers=1)

    def trained(bootstrap: bool, seed: int = 0) -> MLPEnsemble:
        ens = MLPEnsemble.from_members([one, one, one])  # identical initial members
        ens.fit(store, TrainConfig(**{**cfg.__dict__, "seed": seed}), bootstrap=bootstrap)
        return ens

    obs, act = torch.randn(4, 1, OBS), torch.randn(4, 1, ACT)
    same, boot, other_seed = (
        m.predict_delta(obs, act).detach()
        for m in (trained(False), trained(True), trained(True, seed=1))
    )
    # Without the resample the members see the same batches and stay identical; with it
    # each member learns from its own episodes, and another training seed resamples again.
    torch.testing.assert_close(same[1], same[0])
    torch.testing.assert_close(same[2], same[0])
    assert not torch.allclose(boot[0], boot[1]) and not torch.allclose(boot[1], boot[2])
    assert not torch.allclose(boot, other_seed)


def old_layout(cls, members: list) -> dict:
    """The state_dict the ensembles wrote before they were vectorized."""
    return {f"members.{i}.{k}": v for i, m in enumerate(members) for k, v in m.state_dict().items()}


@pytest.mark.parametrize("cls", ENSEMBLES)
def test_a_checkpoint_of_the_per_member_layout_is_refused(cls, tmp_path):
    members = [cls.member_class(OBS, ACT, hidden=8, layers=2) for _ in range(3)]
    ens = cls(members=3, obs_dim=OBS, action_dim=ACT, hidden=8, layers=2)
    ens.save(tmp_path / "new.pt")
    ckpt = load_checkpoint(tmp_path / "new.pt")
    ckpt["state_dict"] = old_layout(cls, members)
    torch.save(ckpt | {"format": "tdm_mbrl.checkpoint/1"}, tmp_path / "old.pt")
    with pytest.raises(ValueError, match="format 'tdm_mbrl.checkpoint/1'.*retrain the model"):
        DynamicsModel.load(tmp_path / "old.pt")
    torch.save(ckpt, tmp_path / "relabelled.pt")  # the current version on the old layout
    with pytest.raises(ValueError, match=r"does not match its config: \d+ tensors missing"):
        DynamicsModel.load(tmp_path / "relabelled.pt")


@pytest.mark.parametrize("cls", ENSEMBLES)
def test_save_load_round_trip_keeps_the_stacked_weights(cls, tmp_path):
    kw = {"propagation": "ts", "particles": 5} if cls is ProbabilisticEnsemble else {}
    ens = ensemble(cls, **kw)
    ens.save(tmp_path / "ens.pt", note="x")
    state = load_checkpoint(tmp_path / "ens.pt")["state_dict"]
    assert state["net.0.weight"].shape == (3, OBS + ACT, 8)  # one (E, in, out) per layer
    assert not any(k.startswith("members.") for k in state)
    back = DynamicsModel.load(tmp_path / "ens.pt")
    assert type(back) is cls and back.config_dict() == ens.config_dict()
    for k, v in ens.state_dict().items():
        torch.testing.assert_close(back.state_dict()[k], v, rtol=0, atol=0)
    if cls is ProbabilisticEnsemble:
        assert back.propagation == "ts" and back.particles == 5
        args = (torch.randn(1, 1, OBS), torch.zeros(1, 0, ACT), torch.rand(3, 4, ACT))
        a = ens.imagine_particles(*args, generator=torch.Generator().manual_seed(0))
        b = back.imagine_particles(*args, generator=torch.Generator().manual_seed(0))
        torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_mbrl_libs_pets_member_config_is_expressible():
    ens = ProbabilisticEnsemble(members=7, obs_dim=OBS, action_dim=ACT)  # the defaults
    linear = [m for m in ens.net if isinstance(m, EnsembleLinear)]
    assert [(m.in_features, m.out_features) for m in linear] == [
        (OBS + ACT, 200), (200, 200), (200, 200), (200, 200), (200, 2 * OBS)
    ]  # fmt: skip
    assert all(m.members == 7 for m in linear)
    assert all(isinstance(m, torch.nn.SiLU) for m in ens.net if not isinstance(m, EnsembleLinear))
    assert bool((ens.max_logvar == 0.5).all()) and bool((ens.min_logvar == -10.0).all())
    assert ens.max_logvar.shape == (7, OBS)
    torch.testing.assert_close(ens.var_bounds_penalty(), torch.tensor(0.01 * 7 * OBS * 10.5))
    assert isinstance(ens.member(6), GaussianMLPDynamics)
    # Weight decay falls on the weight matrices only, as it does for a standalone member.
    opt = ens.configure_optimizers(0.1, 1e-3, (0.9, 0.95), "cpu")
    decayed = {id(p) for g in opt.param_groups if g["weight_decay"] for p in g["params"]}
    assert decayed == {id(m.weight) for m in linear}
