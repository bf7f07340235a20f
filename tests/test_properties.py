"""Property tests (hypothesis): invariants that must hold for every input, not a chosen few.

1. The normalizer's fit, norm and denorm are consistent for any finite data.
2. The batched task rewards and terminations equal Gymnasium's on arbitrary states.
3. The planners only ever return actions within the task's bounds, and are reproducible.
4. Every path of the world model gives the same predictions: the fast KV decode of
   ``imagine`` (:mod:`tdm_mbrl.decode`, both layouts, sliding windows), the library's
   re-encoding reference, the differentiable KV-cached ``open_loop`` of the k-step loss, and
   re-encoding the window with the model's ``forward`` (encode) at every step. Besides the
   drawn cases, :data:`COVERED` pins one case per layout x position scheme x real context.

Every test runs a fixed, derandomized set of examples with no example database, so a CI run
sees exactly what a local run sees; the example counts keep the file to a few seconds.
"""

from __future__ import annotations

import functools
import itertools

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from tensordict import TensorDict

from tdm_mbrl.controllers import make_planner
from tdm_mbrl.controllers.optim import CEMOptimizer, MPPIOptimizer
from tdm_mbrl.data import MASK_KEY
from tdm_mbrl.envs import ModelBasedEnv, PendulumDynamics, get_task
from tdm_mbrl.normalizer import Normalizer
from tdm_mbrl.world_model import TransformerWorldModel, WorldModelConfig

# Shared by every @settings below: reproducible (derandomized, no database of past failures)
# and no per-example deadline, since the machine may be busy and a deadline would be flaky.
COMMON = dict(
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)


# Tiny tensors: threads only add overhead and scheduling noise.
pytestmark = pytest.mark.usefixtures("one_thread")


def finite(lo: float, hi: float) -> st.SearchStrategy[float]:
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False)


# ============================================================================ 1. normalizer
EPS = 1e-6  # Normalizer.fit's default floor on the std


@st.composite
def datasets(draw) -> tuple[TensorDict, bool]:
    """A dataset ``[N, T]`` whose columns have arbitrary offsets and scales.

    Each column is normal (scale 1e-3..1e3, offset up to 1e4 scales), exactly constant, or
    near-constant (a spread below the std floor).
    """
    n, t = draw(st.integers(1, 4)), draw(st.integers(1, 6))
    obs_dim, act_dim = draw(st.integers(1, 5)), draw(st.integers(1, 3))
    seed = draw(st.integers(0, 2**31 - 1))
    g = torch.Generator().manual_seed(seed)

    def columns(dim: int) -> torch.Tensor:
        cols = []
        for _ in range(dim):
            kind = draw(st.sampled_from(["normal", "normal", "constant", "tiny"]))
            scale = 10.0 ** draw(finite(-3.0, 3.0))
            offset = scale * draw(finite(-1e4, 1e4))
            noise = torch.randn(n, t, generator=g, dtype=torch.float64)
            spread = {"normal": scale, "constant": 0.0, "tiny": 1e-8}[kind]
            cols.append(offset + spread * noise)
        return torch.stack(cols, dim=-1).float()

    obs, act, delta = columns(obs_dim), columns(act_dim), columns(obs_dim)
    td = TensorDict(
        {"observation": obs, "action": act, ("next", "observation"): obs + delta},
        batch_size=[n, t],
    )
    masked = draw(st.booleans())
    if masked:
        # Right padding after a shorter episode (data.py's layout); at least one real step.
        lengths = torch.tensor(draw(st.lists(st.integers(0, t), min_size=n, max_size=n)))
        lengths[draw(st.integers(0, n - 1))] = max(1, int(lengths.max()))
        mask = torch.arange(t) < lengths[:, None]
        # Garbage in the padding: fit must not see it.
        for key in ("observation", "action", ("next", "observation")):
            td[key][~mask] = 1e6
        td[MASK_KEY] = mask
    return td, masked


@given(datasets())
@settings(max_examples=200, **COMMON)
def test_normalizer_round_trip_and_standardizes(case):
    td, masked = case
    norm = Normalizer.fit(td, eps=EPS)
    mask = td[MASK_KEY] if masked else torch.ones(td.batch_size, dtype=torch.bool)
    obs, act = td["observation"][mask], td["action"][mask]  # (M, D): real steps only
    delta = (td["next", "observation"] - td["observation"])[mask]  # what fit sees
    cases = {
        "obs": (obs, norm.norm_obs, norm.obs_mean, norm.obs_std),
        "act": (act, norm.norm_act, norm.act_mean, norm.act_std),
        "delta": (delta, norm.norm_delta, norm.delta_mean, norm.delta_std),
    }
    for name, (x, fwd, mean, std) in cases.items():
        z = fwd(x)
        assert torch.isfinite(z).all(), name
        assert (std >= EPS).all(), name  # the floor keeps constant columns finite
        # Round trip x -> z -> x, to a few float32 roundings of the larger of |x| and |mean|.
        back = norm.denorm_delta(z) if name == "delta" else z * std + mean
        tol = 2.0**-21 * (x.abs().amax(0) + mean.abs())
        assert ((back - x).abs() <= tol).all(), (name, (back - x).abs().max(), tol)
        # Standardized: zero mean everywhere; unit std where the column is not constant
        # (raw std above the floor), at most unit std where the floor applies.
        zd = z.double()
        # The mean is stored in float32: up to half an ulp of |mean| off, i.e. 2^-24 |mean|,
        # which is 2^-24 |mean| / std in normalized units (large for a far-off, narrow column).
        mean_tol = 1e-6 + 2.0**-23 * mean.double().abs() / std.double()
        assert (zd.mean(0).abs() <= mean_tol).all(), (name, zd.mean(0), mean_tol)
        z_std = zd.std(0, unbiased=False)
        live = x.double().std(0, unbiased=False) > EPS
        torch.testing.assert_close(z_std[live], torch.ones_like(z_std[live]), rtol=1e-5, atol=0)
        assert (z_std[~live] <= 1.0 + 1e-5).all(), (name, z_std)


# ============================================================================ 2. rewards
@functools.cache
def gym_env(env_id: str):
    # One bare env per task (no wrappers: their checks would refuse states set by hand).
    return get_task(env_id).make_unwrapped_env()


def _step(rows: dict[str, list], env, obs: np.ndarray, action: np.ndarray, env_action) -> None:
    """Step the real env from the state just set (observed as ``obs``) and record it all."""
    next_obs, reward, terminated, _, _ = env.step(env_action)
    values = (obs, action, next_obs, reward, terminated)
    for key, value in zip(("obs", "act", "next", "rew", "term"), values, strict=True):
        rows.setdefault(key, []).append(value)


def _compare(task, rows: dict[str, list]) -> None:
    """Batched reward_fn/termination_fn against Gymnasium's per-step values.

    ``rows["ok"]``, when present, marks the steps to compare (all by default).
    """
    obs, action, next_obs = (
        torch.as_tensor(np.stack(rows[k])).double() for k in ("obs", "act", "next")
    )
    reward = torch.tensor(rows["rew"], dtype=torch.float64)
    terminated = torch.tensor(rows["term"])
    ok = torch.tensor(rows["ok"]) if "ok" in rows else torch.ones_like(terminated)
    ours = task.reward_fn(obs, action, next_obs)
    done = task.termination_fn(obs, action, next_obs)
    assert ours.shape == reward.shape and done.shape == terminated.shape
    assert done.dtype == torch.bool
    torch.testing.assert_close(ours[ok], reward[ok], rtol=1e-5, atol=1e-5)
    assert torch.equal(done[ok], terminated[ok])


@given(
    hnp.arrays(np.float64, st.tuples(st.integers(1, 16), st.just(3)), elements=finite(-1, 1)),
)
@settings(max_examples=100, **COMMON)
def test_pendulum_reward_equals_gymnasium(unit):
    # Rows of [th, thdot, u] in [-1, 1], scaled: any unwrapped angle (states are not wrapped
    # by Gymnasium), any reachable speed, and torques beyond the +-2 bound (clipped by gym).
    task, env = get_task("Pendulum-v1"), gym_env("Pendulum-v1")
    rows: dict[str, list] = {}
    for th, thdot, u in unit * np.array([20.0, 8.0, 4.0]):
        env.state = np.array([th, thdot])
        action = np.array([u], dtype=np.float32)
        _step(rows, env, env._get_obs(), action, action)  # float32 obs, as the env returns
    _compare(task, rows)


@given(
    hnp.arrays(np.float64, st.tuples(st.integers(1, 16), st.just(4)), elements=finite(-1, 1)),
    st.data(),
)
@settings(max_examples=100, **COMMON)
def test_acrobot_reward_and_termination_equal_gymnasium(unit, data):
    # States [th1, th2, dth1, dth2] anywhere in the state space, so some steps (about one in
    # six) end above the goal line and terminate.
    task, env = get_task("Acrobot-v1"), gym_env("Acrobot-v1")
    bounds = np.array([np.pi, np.pi, env.MAX_VEL_1, env.MAX_VEL_2])
    indices = data.draw(st.lists(st.integers(0, 2), min_size=len(unit), max_size=len(unit)))
    rows: dict[str, list] = {"ok": []}
    for state, index in zip(unit * bounds, indices, strict=True):
        env.state = state
        action = task.from_env_action(index)  # model space: one-hot
        _step(rows, env, env._get_ob(), action, task.to_env_action(action))
        s = env.state  # float64; the observation is its float32 rounding
        height = -np.cos(s[0]) - np.cos(s[0] + s[1])
        # Within float32 rounding of the goal line the observation cannot tell the sides apart.
        rows["ok"].append(abs(height - task.goal_height) > 1e-5)
    _compare(task, rows)


@given(
    hnp.arrays(np.float64, st.tuples(st.integers(1, 6), st.just(24)), elements=finite(-1, 1)),
)
@settings(max_examples=40, **COMMON)
def test_half_cheetah_reward_equals_gymnasium(unit):
    # Rows of [qpos (9), qvel (9), action (6)]: x anywhere in +-10 m (obs[0] is kept), the
    # body within reach of its usual poses, and actions beyond the +-1 control range (gym's
    # control cost uses the action as given).
    task, env = get_task("HalfCheetah-v5"), gym_env("HalfCheetah-v5")
    env.reset(seed=0)
    scale = np.concatenate([[10.0, 0.3], np.full(7, 0.8), np.full(9, 5.0), np.full(6, 1.5)])
    rows: dict[str, list] = {}
    for row in unit * scale:
        qpos, qvel, action = env.init_qpos + row[:9], row[9:18], row[18:].astype(np.float32)
        env.set_state(qpos, qvel)
        _step(rows, env, env._get_obs(), action, action)
    assert rows["obs"][0][0] == env.init_qpos[0] + unit[0, 0] * 10.0  # obs[0] is x
    _compare(task, rows)


# ============================================================================ 3. planners
@st.composite
def optimizer_cases(draw):
    """An optimizer with arbitrary bounds and settings, and an objective with many ties.

    Flat and piecewise-constant returns are the common case, not a corner: Acrobot's reward is
    -1 on every step until the goal, so all candidates that miss it score the same.
    """
    kind = draw(st.sampled_from(["mppi", "cem"]))
    a, h = draw(st.integers(1, 3)), draw(st.integers(1, 4))
    n = draw(st.integers(2, 64))
    low = np.array(draw(st.lists(finite(-3.0, 3.0), min_size=a, max_size=a)))
    width = 10.0 ** np.array(draw(st.lists(finite(-2.0, 1.0), min_size=a, max_size=a)))
    s = dict(
        horizon=h,
        num_samples=n,
        # From a local search to nearly every sample clamped at a bound, per dimension.
        noise_sigma=(width * 10.0 ** draw(finite(-2.0, 3.0))).tolist(),
        iterations=draw(st.integers(1, 3)),
        momentum=draw(st.sampled_from([0.0, 0.1, 0.5, 0.9])),
        seed=draw(st.integers(0, 2**16)),
    )
    if kind == "mppi":
        s["temperature"] = 10.0 ** draw(finite(-4.0, 2.0))
    else:
        s["num_elites"] = draw(st.integers(1, n))
        s["min_std"] = draw(st.sampled_from([0.0, 0.05, 0.5]))
        s["return_best"] = draw(st.booleans())
    # Linear returns; zero weights make the coordinates they cover irrelevant, so candidates
    # that differ only there tie (as steps after an Acrobot termination do).
    weight = st.one_of(st.sampled_from([0.0, 1.0, -1.0]), finite(-1.0, 1.0))
    w = torch.tensor(draw(st.lists(weight, min_size=h * a, max_size=h * a)))
    quantum = 10.0 ** draw(finite(-3.0, 3.0))  # returns rounded to this: ties
    calls = draw(st.integers(1, 3))
    return kind, a, low, low + width, s, w.view(h, a).float(), quantum, calls


# The failures hypothesis found before the fix (shrunk), kept as fixed examples: with every
# weighted candidate on the upper bound, the float32 average rounded one ulp above it.
@example(
    case=(
        "mppi", 1, np.array([3.0]), np.array([6.16227766]),
        dict(horizon=1, num_samples=35, noise_sigma=1.0, iterations=1, momentum=0.0, seed=0,
             temperature=1.0),
        torch.tensor([[1.0]]), 0.01, 2,
    )
)  # fmt: skip
@example(
    case=(
        "cem", 2, np.array([0.0, -1.0]), np.array([1.0, 0.77827941]),
        dict(horizon=1, num_samples=31, noise_sigma=[1.0, 1.7782794100389228], iterations=1,
             momentum=0.0, seed=0, num_elites=12, min_std=0.0, return_best=False),
        torch.tensor([[0.0, 1.0]]), 0.1, 1,
    )
)  # fmt: skip
@given(optimizer_cases())
@settings(max_examples=200, **COMMON)  # 800 under -m slow
def test_optimizer_plans_and_samples_within_bounds(case):
    kind, a, low, high, s, w, quantum, calls = case
    cls = MPPIOptimizer if kind == "mppi" else CEMOptimizer
    opt = cls(a, low.tolist(), high.tolist(), **s)
    lo, hi = opt.low, opt.high  # the float32 bounds the optimizer works with
    seen = []

    def objective(actions: torch.Tensor) -> torch.Tensor:
        seen.append(actions.clone())
        return torch.floor((actions * w).sum(dim=(1, 2)) / quantum)

    for _ in range(calls):  # later calls start from the shifted (warm-start) plan
        plan = opt.optimize(objective)
        assert plan.shape == (s["horizon"], a) and torch.isfinite(plan).all()
        # Exactly within the bounds: not even one rounding step outside.
        assert (plan >= lo).all() and (plan <= hi).all(), (plan, lo, hi)
        assert (opt.mean >= lo).all() and (opt.mean <= hi).all()
    samples = torch.cat(seen)
    assert (samples >= lo).all() and (samples <= hi).all()


@functools.cache
def tiny_model(env_id: str) -> TransformerWorldModel:
    """A 1-layer transformer with random weights: any dynamics, possibly wild."""
    task = get_task(env_id)
    cfg = WorldModelConfig(
        obs_dim=task.obs_dim, action_dim=task.action_dim, context_length=4, n_layer=1, n_embd=16
    )
    with torch.random.fork_rng(devices=[]):  # leave the global RNG as other tests expect it
        torch.manual_seed(0)
        model = TransformerWorldModel(cfg).eval()
        with torch.no_grad():
            for p in model.parameters():
                p.add_(0.3 * torch.randn_like(p))
    return model


def angles_obs(env_id: str, unit: np.ndarray) -> np.ndarray:
    """An observation of the task from numbers in [-1, 1] (valid cos/sin pairs)."""
    if env_id == "Pendulum-v1":
        th, thdot = np.pi * unit[0], 8.0 * unit[1]
        return np.array([np.cos(th), np.sin(th), thdot], dtype=np.float32)
    if env_id == "Acrobot-v1":
        th1, th2 = np.pi * unit[0], np.pi * unit[1]
        vel = [4 * np.pi * unit[2], 9 * np.pi * unit[3]]
        return np.array([np.cos(th1), np.sin(th1), np.cos(th2), np.sin(th2), *vel], np.float32)
    return (5.0 * unit[:18]).astype(np.float32)


@st.composite
def planner_cases(draw) -> tuple[str, str, dict, list[np.ndarray]]:
    env_id = draw(st.sampled_from(["Pendulum-v1", "Acrobot-v1", "HalfCheetah-v5"]))
    kind = draw(st.sampled_from(["mppi", "cem"]))
    num_samples = draw(st.integers(2, 48))
    s = dict(
        horizon=draw(st.integers(1, 8)),
        num_samples=num_samples,
        # From barely moving to almost every sample clamped at a bound.
        noise_sigma=10.0 ** draw(finite(-2.0, 1.5)),
        iterations=draw(st.integers(1, 3)),
        momentum=draw(st.sampled_from([0.0, 0.1, 0.5, 0.9])),
        seed=draw(st.integers(0, 2**16)),
    )
    if kind == "mppi":
        s["temperature"] = 10.0 ** draw(finite(-4.0, 2.0))  # greedy to nearly uniform
    else:
        s["num_elites"] = draw(st.integers(1, num_samples))
        s["min_std"] = draw(st.sampled_from([0.0, 0.05, 0.5]))
        s["return_best"] = draw(st.booleans())
    steps = draw(st.integers(1, 3))
    obs = [
        angles_obs(env_id, np.asarray(draw(st.lists(finite(-1, 1), min_size=18, max_size=18))))
        for _ in range(steps)
    ]
    return env_id, kind, s, obs


def _run_planner(env_id: str, kind: str, s: dict, observations: list[np.ndarray]) -> np.ndarray:
    model = PendulumDynamics() if env_id == "Pendulum-v1" else tiny_model(env_id)
    policy = make_planner(kind, ModelBasedEnv(model, env_id), **s)
    policy.reset()
    # A few control steps on a given observation sequence: later steps plan from a warm start
    # and a real context, as in a closed loop.
    return np.stack([policy.act(obs) for obs in observations])


@given(planner_cases())
@settings(max_examples=30, **COMMON)  # 100 under -m slow
def test_planner_actions_within_bounds_and_reproducible(case):
    env_id, kind, s, observations = case
    task = get_task(env_id)
    actions = _run_planner(env_id, kind, s, observations)
    assert actions.shape == (len(observations), task.action_dim)
    assert actions.dtype == np.float32 and np.isfinite(actions).all()
    low, high = task.action_low.numpy(), task.action_high.numpy()
    # Exactly within the bounds: not even a rounding step outside.
    assert (actions >= low).all() and (actions <= high).all(), (actions, low, high)
    if task.discrete:
        # An exact one-hot, and its gym action a valid Discrete(3) index.
        assert ((actions == 0) | (actions == 1)).all() and (actions.sum(-1) == 1).all()
        for a in actions:
            index = task.to_env_action(a)
            assert isinstance(index, int) and 0 <= index < task.action_dim
    # The same seed gives the same actions (a fresh planner on a fresh env).
    np.testing.assert_array_equal(_run_planner(env_id, kind, s, observations), actions)


# ============================================================================ 4. imagine
SHAPES = ("shared", "per_candidate", "batched")  # (N, H, A) from B=1 or B=N; (B, N, H, A)
CONTEXTS = ("short", "full", "sliding")  # history shorter than / filling the window; sliding
INVARIANT = ("none", "one", "several")  # observation dims hidden from the model's input


@st.composite
def imagine_cases(draw):
    """A point of the model's configuration space and a history/candidate shape on it."""
    layout = draw(st.sampled_from(["step", "interleaved"]))
    pos = draw(st.sampled_from(["rope", "learned"]))
    obs_dim = draw(st.integers(1, 5))
    kind = draw(st.sampled_from(INVARIANT))
    dims = st.integers(0, obs_dim - 1)
    invariant = {
        "none": (),
        "one": (draw(dims),),
        "several": tuple(
            draw(st.lists(dims, min_size=min(2, obs_dim), max_size=obs_dim, unique=True))
        ),
    }[kind]
    heads = draw(st.sampled_from([(False, False), (True, False), (True, True)]))
    cfg = WorldModelConfig(
        obs_dim=obs_dim,
        action_dim=draw(st.integers(1, 3)),
        context_length=(length := draw(st.integers(1, 8))),
        n_layer=draw(st.integers(1, 2)),
        n_head=draw(st.sampled_from([1, 2, 4])),
        n_embd=draw(st.sampled_from([16, 32])),
        layout=layout,
        pos=pos,
        reward=heads[0],
        termination=heads[1],
    )
    context = draw(st.sampled_from(CONTEXTS))
    if context == "short":  # history and imagined steps fit in the window: all on the cache
        t = draw(st.integers(1, max(1, length - 1)))
        h = draw(st.integers(1, length - t + 1))
    elif context == "full":  # the history fills the window, or is longer than it
        t = draw(st.integers(length, length + 4))
        h = draw(st.integers(1, 6))
    else:  # imagined steps slide the window past the block size
        t = draw(st.integers(1, length))
        h = draw(st.integers(length - t + 2, length - t + 8))
    n = draw(st.integers(1, 5))
    shape = draw(st.sampled_from(SHAPES))
    b = {"shared": 1, "per_candidate": n, "batched": draw(st.integers(2, 3))}[shape]
    pad = draw(st.lists(st.integers(0, t - 1), min_size=b, max_size=b))  # x_t always real
    return cfg, invariant, t, h, n, shape, pad, draw(st.integers(0, 2**31 - 1))


def trained_like(cfg: WorldModelConfig, g: torch.Generator, invariant: tuple = ()) -> tuple:
    """Random model with weights off their init and a fitted, far-from-identity normalizer;
    also the mean and std of its observations and actions, to draw data like its training's."""
    with torch.random.fork_rng(devices=[]):  # the init draws from the global RNG: keep it
        torch.manual_seed(int(torch.randint(2**31, (1,), generator=g)))
        model = TransformerWorldModel(cfg).eval()
    o, a = cfg.obs_dim, cfg.action_dim
    obs = 3 * torch.randn(o, generator=g) + (0.2 + 2 * torch.rand(o, generator=g)) * torch.randn(
        8, 6, o, generator=g
    )
    act = torch.randn(a, generator=g) + (0.2 + 2 * torch.rand(a, generator=g)) * torch.randn(
        8, 6, a, generator=g
    )
    nxt = obs + 0.3 * torch.rand(o, generator=g) * torch.randn(8, 6, o, generator=g)
    td = TensorDict({"observation": obs, "action": act, ("next", "observation"): nxt}, [8, 6])
    model.normalizer.load_state_dict(Normalizer.fit(td, invariant_obs=invariant).state_dict())
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.2 * torch.randn(p.shape, generator=g))
    return model, obs.mean((0, 1)), obs.std((0, 1)), act.mean((0, 1)), act.std((0, 1))


def reencode(model, obs, act, actions, mask) -> torch.Tensor:
    """The model's semantics, written out: predict each step from the last ``context_length``
    steps of the full sequence, re-encoded from scratch by the model's ``forward``."""
    n, h, _ = actions.shape
    obs, act, mask = obs.expand(n, -1, -1), act.expand(n, -1, -1), mask.expand(n, -1)
    L = model.context_length
    preds = []
    for k in range(h):
        act = torch.cat([act, actions[:, k : k + 1]], dim=1)  # u_0..u_{t+k}
        window = {"observation": obs[:, -L:], "action": act[:, -L:], MASK_KEY: mask[:, -L:]}
        td = TensorDict(window, batch_size=mask[:, -L:].shape)
        nxt = model(td)["next", "observation"][:, -1:]
        preds.append(nxt)
        obs = torch.cat([obs, nxt], dim=1)
        mask = torch.cat([mask, mask.new_ones(n, 1)], dim=1)
    return torch.cat(preds, dim=1)


def reencode_any(model, obs, act, actions, mask) -> torch.Tensor:
    """:func:`reencode` for every candidate shape :meth:`imagine` takes."""
    if actions.dim() == 4:  # (B, N, H, A): B histories with N candidates each
        return torch.stack(
            [
                reencode(model, *x)
                for x in zip(obs[:, None], act[:, None], actions, mask[:, None], strict=True)
            ]
        )
    if obs.shape[0] == 1:
        return reencode(model, obs, act, actions, mask)
    return torch.cat(
        [
            reencode(model, *x)
            for x in zip(obs[:, None], act[:, None], actions[:, None], mask[:, None], strict=True)
        ]
    )


#: Examples of the default run; ``pytest -m slow`` runs the same property over many more.
IMAGINE_EXAMPLES = 40
#: ``imagine``'s fast KV decode and the library's re-encoding reference.
PATHS = ("fast", "reference")


def imagine_on(model, path: str, *inputs) -> torch.Tensor:
    return model.imagine(*inputs, reference=path == "reference")


def open_loop_any(model, obs, act, actions, mask) -> torch.Tensor:
    """:meth:`TransformerWorldModel.open_loop` (one history per row) for every candidate shape
    :meth:`imagine` takes: each history repeated for its candidates."""
    if actions.dim() == 4:  # (B, N, H, A)
        b, n, h, a = actions.shape
        rows = lambda x: x.repeat_interleave(n, dim=0)  # noqa: E731
        pred = model.open_loop(rows(obs), rows(act), actions.reshape(b * n, h, a), rows(mask))
        return pred.view(b, n, h, -1)
    n = actions.shape[0]
    if obs.shape[0] == 1:
        obs, act, mask = obs.expand(n, -1, -1), act.expand(n, -1, -1), mask.expand(n, -1)
    return model.open_loop(obs, act, actions, mask)


def head_outputs(model, obs, actions, preds) -> list[torch.Tensor]:
    """The learned reward and termination of each imagined transition."""
    heads = getattr(model, "transition_heads", None)
    if heads is None:
        return []
    x_t = obs[:, -1:] if actions.dim() == 3 else obs[:, None, -1:]  # (B, 1, O) or (B, 1, 1, O)
    x = torch.cat([x_t.expand(*preds.shape[:-2], 1, -1), preds[..., :-1, :]], dim=-2)
    return [y for y in heads(x, actions, preds, model.normalizer) if y is not None]


#: One case (config, invariant, t, h, n, shape, pad, seed) per layout x position scheme x
#: real context: "short" (history and rollout fit the window: every path, open_loop
#: included), "full" (the history fills the window) and "sliding" (the rollout slides it).
COVERED = [
    (
        WorldModelConfig(
            obs_dim=3, action_dim=2, context_length=4, n_layer=2, n_head=2, n_embd=16,
            layout=layout, pos=pos,
        ),
        (1,) if pos == "rope" else (),
        *{
            "short": (2, 3, 3, "shared", [0]),
            "full": (5, 2, 2, "per_candidate", [0, 3]),
            "sliding": (3, 5, 3, "batched", [0, 2]),
        }[context],
        11,
    )
    for layout, pos, context in itertools.product(
        ("step", "interleaved"), ("rope", "learned"), CONTEXTS
    )
]  # fmt: skip


def _covered(test):
    for case in COVERED:
        test = example(case)(test)
    return test


@_covered
@given(imagine_cases())
@settings(max_examples=IMAGINE_EXAMPLES, **COMMON)
@example(  # HalfCheetah's case: x (dim 0) invariant, the folded rotary decode, one history
    (WorldModelConfig(obs_dim=4, action_dim=2, context_length=6, n_layer=2, n_head=2, n_embd=16),
     (0,), 3, 4, 5, "shared", [0], 7)
)  # fmt: skip
def test_every_imagine_path_equals_reencoding_and_ignores_invariant_dims(case):
    """Across layouts x positions x invariant dims x real context (sliding windows included)
    x heads x widths and head counts x shapes, the fast KV decode, the library's re-encoding
    and, where history and rollout fit the window, the differentiable ``open_loop`` all equal
    re-encoding with ``forward``; shifting an invariant dim moves only that dim, by the
    shift. The drawn cases run besides :data:`COVERED`'s, which pin every layout x position
    scheme x real context."""
    cfg, invariant, t, h, n, shape, pad, seed = case
    g = torch.Generator().manual_seed(seed)
    model, om, os_, am, as_ = trained_like(cfg, g, invariant)
    b = len(pad)
    obs = om + os_ * torch.randn(b, t, cfg.obs_dim, generator=g)
    act = am + as_ * torch.randn(b, t - 1, cfg.action_dim, generator=g)
    mask = torch.arange(t) >= torch.tensor(pad)[:, None]  # left padding per history
    # Garbage in the padding: it must be invisible to every path.
    obs[~mask] = 1e3
    act[~mask[:, :-1]] = -1e3  # u_j belongs to step j
    cand_shape = (b, n, h) if shape == "batched" else (n, h)
    actions = am + as_ * torch.randn(*cand_shape, cfg.action_dim, generator=g)
    shifted = obs.clone()
    shifted[..., list(invariant)] += 10.0  # e.g. HalfCheetah 10 m further along x
    keep = [i for i in range(cfg.obs_dim) if i not in invariant]
    with torch.no_grad():
        truth = reencode_any(model, obs, act, actions, mask)
        assert truth.shape == (*cand_shape, cfg.obs_dim)
        for path in PATHS:
            pred = imagine_on(model, path, obs, act, actions, mask)
            torch.testing.assert_close(pred, truth, atol=1e-5, rtol=1e-5, msg=path)
            moved = imagine_on(model, path, shifted, act, actions, mask)
            torch.testing.assert_close(moved[..., keep], pred[..., keep], atol=1e-5, rtol=1e-5)
            torch.testing.assert_close(
                moved[..., list(invariant)] - 10.0, pred[..., list(invariant)], atol=1e-4, rtol=0
            )
            for before, after in zip(
                head_outputs(model, obs, actions, pred),
                head_outputs(model, shifted, actions, moved),
                strict=True,
            ):
                # The heads read x_{t+1} - x_t: its rounding at |x| + 10 is scaled up by
                # 1 / delta_std, so the tolerance is looser; reading x itself would move them by O(1).
                torch.testing.assert_close(after, before, atol=1e-3, rtol=1e-3)
        if t + h - 1 <= cfg.context_length:  # the open loop never slides the window
            pred = open_loop_any(model, obs, act, actions, mask)
            torch.testing.assert_close(pred, truth, atol=1e-5, rtol=1e-5, msg="open_loop")


@pytest.mark.slow
@given(imagine_cases())
@settings(max_examples=1500, **COMMON)
def test_every_imagine_path_equals_reencoding_many_examples(case):
    test_every_imagine_path_equals_reencoding_and_ignores_invariant_dims.hypothesis.inner_test(case)


@pytest.mark.slow
@given(optimizer_cases())
@settings(max_examples=800, **COMMON)
def test_optimizer_plans_and_samples_within_bounds_many_examples(case):
    test_optimizer_plans_and_samples_within_bounds.hypothesis.inner_test(case)


@pytest.mark.slow
@given(planner_cases())
@settings(max_examples=100, **COMMON)
def test_planner_actions_within_bounds_and_reproducible_many_examples(case):
    test_planner_actions_within_bounds_and_reproducible.hypothesis.inner_test(case)
