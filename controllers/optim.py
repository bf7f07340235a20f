"""Sampling-based trajectory optimizers over batched action sequences.

The optimizers know nothing about models: they maximize any ``objective(actions) -> returns``
with ``actions`` of shape ``(N, H, A)`` and ``returns`` of shape ``(N,)``; with
``batch_size=B`` they solve B independent problems at once, ``(B, N, H, A) -> (B, N)``, each
with its own warm start and its own seeded generator, so problem ``b`` gets exactly what an
unbatched optimizer with that seed would. ``optimize(objective, candidates=...)`` also takes
sequences proposed from elsewhere (a policy prior's): they take the last slots of every
iteration's samples, are scored with them and enter the update like any sample, and the
optimizer never asks where they came from. The planning policies
(:class:`~tdm_mbrl.controllers.MPPI`, :class:`~tdm_mbrl.controllers.CEM`) build that objective
from a :class:`~tdm_mbrl.envs.ModelBasedEnv`.

Both run in a real-time control loop, so everything that can be decided once is decided in
``__init__``: buffers are pre-allocated, and one iteration is a fixed handful of tensor ops with
no Python loop over samples and no host synchronisation.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, fields
from typing import TYPE_CHECKING, Any, Self

import torch
from torch import Tensor

if TYPE_CHECKING:
    from tdm_mbrl.envs.tasks import Task

Objective = Callable[[Tensor], Tensor]


def _as_action_tensor(
    value: float | Sequence[float] | Tensor, action_dim: int, name: str, device: torch.device
) -> Tensor:
    t = torch.as_tensor(value, dtype=torch.float32, device=device)
    if t.ndim == 0:
        t = t.expand(action_dim)
    if t.shape != (action_dim,):
        raise ValueError(
            f"{name} must be a scalar or have shape ({action_dim},), got {tuple(t.shape)}"
        )
    return t.clone()


@dataclass
class SamplingSettings:
    """Settings shared by the sampling optimizers, declared once; defaults tuned on Pendulum-v1.

    The planners (:class:`~tdm_mbrl.controllers.MPPI`, :class:`~tdm_mbrl.controllers.CEM`)
    take an instance, or keyword overrides of its fields; the optimizers take them as keyword
    arguments; scripts nest the dataclasses in their arguments. Values are checked and
    converted to plain Python types on construction.
    """

    horizon: int = 20  # planning horizon H
    num_samples: int = 200  # candidate sequences N per iteration
    # std of the sampling noise, scalar or (A,) (an (A,) tensor works too); None: a fraction
    # of the action range
    noise_sigma: float | Sequence[float] | None = None
    iterations: int = 1  # optimization iterations per call
    momentum: float = 0.0  # weight kept on the previous mean at each update
    seed: int = 0  # seed of the private torch.Generator; reset() restarts it

    def __post_init__(self) -> None:
        if self.horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {self.horizon}")
        if self.num_samples < 2:
            raise ValueError(f"num_samples must be >= 2, got {self.num_samples}")
        if self.iterations < 1:
            raise ValueError(f"iterations must be >= 1, got {self.iterations}")
        if not 0.0 <= self.momentum < 1.0:
            raise ValueError(f"momentum must be in [0, 1), got {self.momentum}")
        self.horizon, self.num_samples = int(self.horizon), int(self.num_samples)
        self.iterations, self.momentum, self.seed = (
            int(self.iterations),
            float(self.momentum),
            int(self.seed),
        )


@dataclass
class MPPISettings(SamplingSettings):
    """:class:`MPPIOptimizer`'s settings: the shared ones plus the softmax temperature."""

    temperature: float = 0.2  # softmax temperature on the returns; smaller is greedier

    def __post_init__(self) -> None:
        if self.temperature <= 0:
            raise ValueError(f"temperature must be positive, got {self.temperature}")
        super().__post_init__()
        self.temperature = float(self.temperature)


@dataclass
class CEMSettings(SamplingSettings):
    """:class:`CEMOptimizer`'s settings: the shared ones (other defaults) plus elites."""

    num_samples: int = 100  # candidate sequences N per iteration
    iterations: int = 2  # optimization iterations per call
    momentum: float = 0.1  # weight kept on the previous mean and std (mbrl-lib's alpha)
    num_elites: int = 10  # best samples that define the next distribution
    min_std: float = 0.05  # floor of the std, so the search never collapses completely
    return_best: bool = False  # return the best sequence seen instead of the final mean

    def __post_init__(self) -> None:
        super().__post_init__()
        if not 1 <= self.num_elites <= self.num_samples:
            raise ValueError(f"num_elites must be in [1, num_samples], got {self.num_elites}")
        if self.min_std < 0:
            raise ValueError(f"min_std must be >= 0, got {self.min_std}")
        self.num_elites, self.min_std = int(self.num_elites), float(self.min_std)


class _SamplingOptimizer:
    """Shared state of the sampling optimizers: bounds, mean plans, buffers, generators.

    Subclasses name their settings dataclass in ``Settings``; every field becomes an attribute
    of the optimizer (``noise_sigma`` as an ``(A,)`` tensor). The state is always batched over
    ``P`` problems (``P = batch_size``, or 1 when ``batch_size`` is None); ``optimize`` hides
    the batch dimension of an unbatched optimizer.
    """

    Settings: type[SamplingSettings] = SamplingSettings
    _default_sigma_fraction = 0.5  # noise_sigma=None: this fraction of the action range
    horizon: int
    num_samples: int
    iterations: int
    momentum: float
    seed: int
    noise_sigma: Tensor  # (A,)

    def __init__(
        self,
        action_dim: int,
        low: float | Sequence[float] | Tensor,
        high: float | Sequence[float] | Tensor,
        *,
        batch_size: int | None = None,
        device: torch.device | str | None = None,
        **settings: Any,
    ) -> None:
        config = self.Settings(**settings)
        if action_dim < 1:
            raise ValueError(f"action_dim must be >= 1, got {action_dim}")
        for f in fields(config):
            setattr(self, f.name, getattr(config, f.name))
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        self.action_dim = int(action_dim)
        self.low = _as_action_tensor(low, action_dim, "low", self.device)  # (A,)
        self.high = _as_action_tensor(high, action_dim, "high", self.device)  # (A,)
        if not bool((self.low < self.high).all()):
            raise ValueError(f"low must be below high, got low={self.low}, high={self.high}")
        noise_sigma = config.noise_sigma
        if noise_sigma is None:
            noise_sigma = self._default_sigma_fraction * (self.high - self.low)
        self.noise_sigma = _as_action_tensor(noise_sigma, action_dim, "noise_sigma", self.device)
        if not bool((self.noise_sigma > 0).all()):
            raise ValueError(f"noise_sigma must be positive, got {self.noise_sigma}")
        # A fresh step of the plan starts at zero action when it is allowed, else mid-range.
        mid = 0.5 * (self.low + self.high)
        zero_ok = (self.low <= 0) & (self.high >= 0)
        self.initial_action = torch.where(zero_ok, torch.zeros_like(mid), mid)  # (A,)
        self._worst = torch.finfo(torch.float32).min
        self.batch_size: int | None = None
        self._mean: Tensor | None = None  # (P, H, A), allocated by resize
        self.resize(batch_size)

    def resize(self, batch_size: int | None, seeds: Sequence[int] | None = None) -> None:
        """Solve ``batch_size`` problems at once from now on (None: one, unbatched), and
        :meth:`reset` them all, problem ``b`` seeded with ``seeds[b]`` (default: ``seed``).

        Buffers are reallocated only when the number of problems changes.
        """
        if batch_size is not None and (isinstance(batch_size, bool) or int(batch_size) < 1):
            raise ValueError(f"batch_size must be None or >= 1, got {batch_size!r}")
        self.batch_size = None if batch_size is None else int(batch_size)
        p = self.batch_size or 1
        if self._mean is None or self._mean.shape[0] != p:
            shape = (p, self.num_samples, self.horizon, self.action_dim)
            self._noise = torch.empty(shape, device=self.device)  # (P, N, H, A)
            self._samples = torch.empty(shape, device=self.device)  # (P, N, H, A)
            self._mean = torch.empty(p, self.horizon, self.action_dim, device=self.device)
            self._generators = [torch.Generator(device=self.device) for _ in range(p)]
            self._allocate()
        self.reset(seeds=[self.seed] * p if seeds is None else seeds)

    @property
    def _problems(self) -> int:
        """P: the problems solved at once (1 for an unbatched optimizer)."""
        return self.batch_size or 1

    def _allocate(self) -> None:
        """Subclass buffers beyond the shared ones; called whenever the batch size changes."""

    @classmethod
    def for_task(
        cls,
        task: Task,
        device: torch.device | str | None = None,
        batch_size: int | None = None,
        **settings: Any,
    ) -> Self:
        """An optimizer over ``task``'s actions and bounds."""
        return cls(
            task.action_dim,
            task.action_low,
            task.action_high,
            batch_size=batch_size,
            device=device,
            **settings,
        )

    def reset(
        self, envs: Tensor | Sequence[bool] | None = None, seeds: Sequence[int] | None = None
    ) -> None:
        """Forget the warm start and restart the random stream.

        Args:
            envs: a ``(B,)`` bool mask of the problems to reset (batched optimizers only);
                default all of them.
            seeds: the seeds of all ``B`` problems from now on (default: ``seed`` for every
                problem); problem ``b`` restarts its generator from ``seeds[b]``.
        """
        p = self._problems
        if seeds is not None:
            seeds = [int(s) for s in seeds]
            if len(seeds) != p:
                raise ValueError(f"seeds must give one seed per problem ({p}), got {len(seeds)}")
            self._seeds = seeds
        if envs is None:
            chosen = list(range(p))
        else:
            mask = torch.as_tensor(envs, dtype=torch.bool).reshape(-1).cpu()
            if mask.numel() != p:
                raise ValueError(f"envs must be a bool mask of {p} entries, got {mask.numel()}")
            chosen = mask.nonzero().flatten().tolist()
        for b in chosen:
            self._mean[b].copy_(self.initial_action.expand(self.horizon, self.action_dim))
            self._generators[b].manual_seed(self._seeds[b])

    def state_dict(self) -> dict[str, Any]:
        """What the next :meth:`optimize` depends on besides its objective: the number of
        problems, their seeds, warm starts and generator states (for a loop's checkpoint)."""
        return {
            "batch_size": self.batch_size,
            "seeds": list(self._seeds),
            "mean": self._mean.detach().cpu().clone(),
            "generators": [g.get_state() for g in self._generators],
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Continue from :meth:`state_dict`: the next call optimizes as the saved one would."""
        self.resize(state["batch_size"], seeds=state["seeds"])
        self._mean.copy_(state["mean"])
        for gen, saved in zip(self._generators, state["generators"], strict=True):
            gen.set_state(saved)

    def settings(self) -> dict[str, Any]:
        """Constructor settings as plain Python values (for reports)."""
        names = [f.name for f in fields(self.Settings) if f.name != "noise_sigma"]
        out: dict[str, Any] = {k: getattr(self, k) for k in names}
        out["noise_sigma"] = self.noise_sigma.tolist()  # as resolved from the bounds
        return out

    @property
    def mean(self) -> Tensor:
        """The current (warm-start) mean plan, ``(H, A)`` (``(B, H, A)`` batched); a copy."""
        return self._mean.clone() if self.batch_size is not None else self._mean[0].clone()

    def _sample(self, std: Tensor, candidates: Tensor | None = None) -> Tensor:
        """Clamped samples around each mean; sample 0 is the mean itself, and the last ``M``
        are ``candidates`` ``(P, M, H, A)`` where given. ``std`` broadcasts to
        ``(P, N, H, A)``."""
        shape = self._noise.shape[1:]
        # One draw per problem from its own generator: what an unbatched optimizer with that
        # seed draws. P small draws cost microseconds next to scoring P * N rollouts.
        for noise, gen in zip(self._noise, self._generators, strict=True):
            torch.randn(shape, generator=gen, out=noise)
        self._noise[:, 0].zero_()
        torch.addcmul(self._mean[:, None], self._noise, std, out=self._samples)
        self._samples.clamp_(self.low, self.high)  # (P, N, H, A)
        if candidates is not None:
            # The noise of these slots is drawn all the same, so the other samples are the
            # ones an optimizer without candidates draws.
            self._samples[:, self.num_samples - candidates.shape[1] :] = candidates
        return self._samples

    def _candidates(self, candidates: Tensor | None) -> Tensor | None:
        """Given candidates as ``(P, M, H, A)`` float32 on the device, within the bounds, or
        None for none (``M == 0``)."""
        if candidates is None:
            return None
        c = torch.as_tensor(candidates, dtype=torch.float32, device=self.device)
        h, a, n = self.horizon, self.action_dim, self.num_samples
        if self.batch_size is None:
            ok = c.ndim == 3 and c.shape[1:] == (h, a)
            c, expected = c.unsqueeze(0), f"(M, {h}, {a})"
        else:
            ok = c.ndim == 4 and c.shape[0] == self.batch_size and c.shape[2:] == (h, a)
            expected = f"({self.batch_size}, M, {h}, {a})"
        if not ok:
            raise ValueError(f"candidates must have shape {expected}, got {tuple(c.shape)}")
        m = c.shape[1]
        if m == 0:
            return None
        if m >= n:
            raise ValueError(
                f"{m} candidates leave no room for samples: give at most num_samples - 1 = {n - 1}"
            )
        # A non-finite candidate would poison the weighted mean (0 * nan); it becomes the
        # fresh-plan action instead, without a host sync to check for it.
        c = torch.where(torch.isfinite(c), c, self.initial_action)
        return c.clamp(self.low, self.high)

    def _score(self, objective: Objective, samples: Tensor) -> Tensor:
        p, n = self._problems, self.num_samples
        if self.batch_size is None:
            returns = objective(samples[0])
            expected: tuple[int, ...] = (n,)
        else:
            returns = objective(samples)
            expected = (p, n)
        if returns.shape != expected:
            raise ValueError(f"objective must return shape {expected}, got {tuple(returns.shape)}")
        # A diverged rollout is the worst candidate, never a NaN in the plan.
        w = self._worst
        return torch.nan_to_num(returns.float(), nan=w, posinf=w, neginf=w).view(p, n)

    def _shift(self, plan: Tensor) -> None:
        """Warm start: the next call starts from the plan moved one step ahead."""
        self._mean[:, :-1] = plan[:, 1:]
        self._mean[:, -1] = self.initial_action

    def optimize(self, objective: Objective, candidates: Tensor | None = None) -> Tensor:
        """Maximize ``objective`` and return the plan, then shift it for warm start.

        Unbatched: ``objective((N, H, A)) -> (N,)`` and an ``(H, A)`` plan. With
        ``batch_size=B``: ``objective((B, N, H, A)) -> (B, N)`` and ``(B, H, A)`` plans.

        ``candidates`` (``(M, H, A)``, or ``(B, M, H, A)`` batched, ``M < N``): sequences to
        try besides the samples, such as a policy prior's. At every iteration they replace the
        last ``M`` of the ``N`` samples (clamped to the bounds; a non-finite entry becomes the
        fresh-plan action), so they are scored with the samples and weighted (MPPI) or ranked
        (CEM) with them. The samples themselves and the warm start do not change: with
        ``M == 0`` or None the result is exactly that of a call without candidates.
        """
        plan = self._optimize(objective, self._candidates(candidates))  # (P, H, A)
        self._shift(plan)
        return plan if self.batch_size is not None else plan[0]

    def _optimize(self, objective: Objective, candidates: Tensor | None) -> Tensor:
        raise NotImplementedError


class MPPIOptimizer(_SamplingOptimizer):
    """Model Predictive Path Integral optimizer (information-theoretic MPPI, no control cost).

    Each iteration samples ``num_samples`` action sequences around the mean plan (the mean
    itself is one of them), clamps them to the bounds, and replaces the mean by their
    softmax-weighted average, ``w = softmax((R - max R) / temperature)``. The result always lies
    within the bounds: it is a convex combination of clamped samples, clamped once more against
    float32 rounding.

    Args:
        action_dim: action dimension A.
        low, high: action bounds, scalars or ``(A,)``.
        batch_size: None (one problem) or B: plan for B envs at once, each with its own warm
            start and generator (:meth:`resize` changes it; :meth:`reset` takes per-problem
            seeds and a mask of the problems to restart).
        device: where the buffers and samples live.
        settings: keyword arguments of :class:`MPPISettings` (``horizon``, ``num_samples``,
            ``temperature``, ``noise_sigma`` (default half the action range), ``iterations``,
            ``momentum``, ``seed``).

    Example:
        >>> import torch
        >>> opt = MPPIOptimizer(horizon=5, action_dim=1, low=-1.0, high=1.0, num_samples=64)
        >>> target = torch.full((5, 1), 0.5)
        >>> plan = opt.optimize(lambda a: -((a - target) ** 2).sum(dim=(1, 2)))
        >>> plan.shape
        torch.Size([5, 1])
    """

    Settings = MPPISettings
    temperature: float

    @torch.no_grad()
    def _optimize(self, objective: Objective, candidates: Tensor | None) -> Tensor:
        p = self._problems
        flat = self._samples.view(p, self.num_samples, -1)  # (P, N, H*A), shares memory
        for _ in range(self.iterations):
            samples = self._sample(self.noise_sigma, candidates)
            returns = self._score(objective, samples)  # (P, N)
            # Subtracting the max first keeps an all-invalid batch finite (uniform weights).
            best = returns.max(dim=-1, keepdim=True).values
            weights = torch.softmax((returns - best) / self.temperature, dim=-1)  # (P, N)
            new_mean = torch.bmm(weights.unsqueeze(1), flat).view_as(self._mean)  # (P, H, A)
            self._mean.lerp_(new_mean, 1.0 - self.momentum)
            # A convex combination of clamped samples is within the bounds only in exact
            # arithmetic: float32 weights summing to 1 + 1 ulp put the mean of samples that all
            # sit on a bound one ulp outside it (2.0000002 for Pendulum's 2.0), and that mean
            # is the action sent to the env. Clamp away the rounding.
            self._mean.clamp_(self.low, self.high)
        return self._mean.clone()


class CEMOptimizer(_SamplingOptimizer):
    """Cross-entropy method over action sequences, with momentum and a minimum std.

    Each iteration samples ``num_samples`` Gaussian sequences around the mean (the mean itself
    is one of them), clamps them to the bounds, keeps the ``num_elites`` best, and moves the
    mean and std towards the elites' mean and std (``momentum`` is the weight kept on the old
    values). The std restarts from ``noise_sigma`` at every call; the mean warm-starts from the
    shifted previous plan.

    Args:
        action_dim, low, high, batch_size, device: as in :class:`MPPIOptimizer`.
        settings: keyword arguments of :class:`CEMSettings` (``horizon``, ``num_samples``,
            ``num_elites``, ``noise_sigma`` (initial std, default a quarter of the action
            range), ``iterations``, ``momentum``, ``min_std``, ``return_best``, ``seed``).

    Example:
        >>> import torch
        >>> opt = CEMOptimizer(horizon=5, action_dim=1, low=-1.0, high=1.0, num_samples=64,
        ...                    num_elites=8, iterations=3)
        >>> plan = opt.optimize(lambda a: -((a - 0.5) ** 2).sum(dim=(1, 2)))
        >>> bool((plan - 0.5).abs().max() < 0.3)
        True
    """

    Settings = CEMSettings
    _default_sigma_fraction = 0.25
    num_elites: int
    min_std: float
    return_best: bool

    def _allocate(self) -> None:
        self._std = torch.empty_like(self._mean)  # (P, H, A)
        self._best = torch.empty_like(self._mean)  # (P, H, A)
        self._best_return = torch.empty(self._problems, device=self.device)  # (P,)

    @torch.no_grad()
    def _optimize(self, objective: Objective, candidates: Tensor | None) -> Tensor:
        self._std.copy_(self.noise_sigma.expand_as(self._std))
        self._best.copy_(self._mean)
        self._best_return.fill_(self._worst)
        for _ in range(self.iterations):
            samples = self._sample(self._std[:, None], candidates)  # (P, N, H, A)
            returns = self._score(objective, samples)  # (P, N)
            top, idx = torch.topk(returns, self.num_elites, dim=-1, sorted=True)  # (P, K)
            elites = torch.take_along_dim(samples, idx[:, :, None, None], dim=1)  # (P, K, H, A)
            # Track the best sequence without a host sync (no Python `if` on tensors).
            better = (top[:, 0] > self._best_return)[:, None, None]  # (P, 1, 1)
            self._best.copy_(torch.where(better, elites[:, 0], self._best))
            self._best_return.copy_(torch.maximum(top[:, 0], self._best_return))
            self._mean.lerp_(elites.mean(dim=1), 1.0 - self.momentum)
            # The float32 mean of elites that all sit on a bound can round one ulp past it;
            # the mean is the plan (the action sent to the env), so clamp away the rounding.
            self._mean.clamp_(self.low, self.high)
            self._std.lerp_(elites.std(dim=1, correction=0), 1.0 - self.momentum)
            self._std.clamp_(min=self.min_std)
        return self._best.clone() if self.return_best else self._mean.clone()
