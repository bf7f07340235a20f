"""Sampling-based trajectory optimizers over batched action sequences.

The optimizers know nothing about models: they maximize any ``objective(actions) -> returns``
with ``actions`` of shape ``(N, H, A)`` and ``returns`` of shape ``(N,)``. The planning policies
(:class:`~tdm_mbrl.controllers.MPPI`, :class:`~tdm_mbrl.controllers.CEM`) build that objective
from a :class:`~tdm_mbrl.envs.ModelBasedEnv`.

Both run in a real-time control loop, so everything that can be decided once is decided in
``__init__``: buffers are pre-allocated, and one iteration is a fixed handful of tensor ops with
no Python loop over samples and no host synchronisation.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import torch
from torch import Tensor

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


class _SamplingOptimizer:
    """Shared state of the sampling optimizers: bounds, mean plan, buffers, generator."""

    def __init__(
        self,
        horizon: int,
        action_dim: int,
        low: float | Sequence[float] | Tensor,
        high: float | Sequence[float] | Tensor,
        num_samples: int,
        noise_sigma: float | Sequence[float] | Tensor | None,
        iterations: int,
        momentum: float,
        seed: int,
        device: torch.device | str | None,
    ) -> None:
        if horizon < 1 or action_dim < 1:
            raise ValueError(f"horizon and action_dim must be >= 1, got {horizon}, {action_dim}")
        if num_samples < 2:
            raise ValueError(f"num_samples must be >= 2, got {num_samples}")
        if iterations < 1:
            raise ValueError(f"iterations must be >= 1, got {iterations}")
        if not 0.0 <= momentum < 1.0:
            raise ValueError(f"momentum must be in [0, 1), got {momentum}")
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        self.horizon, self.action_dim = int(horizon), int(action_dim)
        self.num_samples, self.iterations = int(num_samples), int(iterations)
        self.momentum, self.seed = float(momentum), int(seed)
        self.low = _as_action_tensor(low, action_dim, "low", self.device)  # (A,)
        self.high = _as_action_tensor(high, action_dim, "high", self.device)  # (A,)
        if not bool((self.low < self.high).all()):
            raise ValueError(f"low must be below high, got low={self.low}, high={self.high}")
        if noise_sigma is None:
            noise_sigma = self._default_sigma_fraction * (self.high - self.low)
        self.noise_sigma = _as_action_tensor(noise_sigma, action_dim, "noise_sigma", self.device)
        if not bool((self.noise_sigma > 0).all()):
            raise ValueError(f"noise_sigma must be positive, got {self.noise_sigma}")
        # A fresh step of the plan starts at zero action when it is allowed, else mid-range.
        mid = 0.5 * (self.low + self.high)
        zero_ok = (self.low <= 0) & (self.high >= 0)
        self.initial_action = torch.where(zero_ok, torch.zeros_like(mid), mid)  # (A,)
        shape = (self.num_samples, self.horizon, self.action_dim)
        self._noise = torch.empty(shape, device=self.device)  # (N, H, A)
        self._samples = torch.empty(shape, device=self.device)  # (N, H, A)
        self._mean = torch.empty(self.horizon, self.action_dim, device=self.device)  # (H, A)
        self._worst = torch.finfo(torch.float32).min
        self._generator = torch.Generator(device=self.device)
        self.reset()

    def reset(self) -> None:
        """Forget the warm start and restart the random stream from ``seed``."""
        self._mean.copy_(self.initial_action.expand_as(self._mean))
        self._generator.manual_seed(self.seed)

    _setting_names: tuple[str, ...] = ("horizon", "num_samples", "iterations", "momentum", "seed")
    _default_sigma_fraction = 0.5  # noise_sigma=None: this fraction of the action range

    def settings(self) -> dict[str, Any]:
        """Constructor settings as plain Python values (for reports)."""
        out: dict[str, Any] = {k: getattr(self, k) for k in self._setting_names}
        out["noise_sigma"] = self.noise_sigma.tolist()
        return out

    @property
    def mean(self) -> Tensor:
        """``(H, A)`` the current (warm-start) mean plan; a copy."""
        return self._mean.clone()

    def _sample(self, std: Tensor) -> Tensor:
        """Clamped samples around the mean; sample 0 is the mean itself."""
        torch.randn(self._noise.shape, generator=self._generator, out=self._noise)
        self._noise[0].zero_()
        torch.addcmul(self._mean, self._noise, std, out=self._samples)
        return self._samples.clamp_(self.low, self.high)  # (N, H, A)

    def _score(self, objective: Objective, samples: Tensor) -> Tensor:
        returns = objective(samples)
        if returns.shape != (self.num_samples,):
            raise ValueError(
                f"objective must return shape ({self.num_samples},), got {tuple(returns.shape)}"
            )
        # A diverged rollout is the worst candidate, never a NaN in the plan.
        w = self._worst
        return torch.nan_to_num(returns.float(), nan=w, posinf=w, neginf=w)  # (N,)

    def _shift(self, plan: Tensor) -> None:
        """Warm start: the next call starts from the plan moved one step ahead."""
        self._mean[:-1] = plan[1:]
        self._mean[-1] = self.initial_action

    def optimize(self, objective: Objective) -> Tensor:
        """Maximize ``objective`` and return the ``(H, A)`` plan; then shift it for warm start."""
        raise NotImplementedError


class MPPIOptimizer(_SamplingOptimizer):
    """Model Predictive Path Integral optimizer (information-theoretic MPPI, no control cost).

    Each iteration samples ``num_samples`` action sequences around the mean plan (the mean
    itself is one of them), clamps them to the bounds, and replaces the mean by their
    softmax-weighted average, ``w = softmax((R - max R) / temperature)``. The result always lies
    within the bounds, since it is a convex combination of clamped samples.

    Args:
        horizon: planning horizon H.
        action_dim: action dimension A.
        low, high: action bounds, scalars or ``(A,)``.
        num_samples: candidate sequences N per iteration.
        temperature: softmax temperature on the returns; smaller is greedier.
        noise_sigma: standard deviation of the sampling noise, scalar or ``(A,)``; default half
            the action range.
        iterations: optimization iterations per call.
        momentum: weight kept on the previous mean at each update (0 = plain MPPI).
        seed: seed of the private ``torch.Generator``; :meth:`reset` restarts it.
        device: where the buffers and samples live.

    Example:
        >>> import torch
        >>> opt = MPPIOptimizer(horizon=5, action_dim=1, low=-1.0, high=1.0, num_samples=64)
        >>> target = torch.full((5, 1), 0.5)
        >>> plan = opt.optimize(lambda a: -((a - target) ** 2).sum(dim=(1, 2)))
        >>> plan.shape
        torch.Size([5, 1])
    """

    _setting_names = _SamplingOptimizer._setting_names + ("temperature",)

    def __init__(
        self,
        horizon: int,
        action_dim: int,
        low: float | Sequence[float] | Tensor,
        high: float | Sequence[float] | Tensor,
        num_samples: int = 256,
        temperature: float = 1.0,
        noise_sigma: float | Sequence[float] | Tensor | None = None,
        iterations: int = 1,
        momentum: float = 0.0,
        seed: int = 0,
        device: torch.device | str | None = None,
    ) -> None:
        if temperature <= 0:
            raise ValueError(f"temperature must be positive, got {temperature}")
        self.temperature = float(temperature)
        super().__init__(
            horizon=horizon,
            action_dim=action_dim,
            low=low,
            high=high,
            num_samples=num_samples,
            noise_sigma=noise_sigma,
            iterations=iterations,
            momentum=momentum,
            seed=seed,
            device=device,
        )

    @torch.no_grad()
    def optimize(self, objective: Objective) -> Tensor:
        flat = self._samples.view(self.num_samples, -1)  # (N, H*A), shares memory
        for _ in range(self.iterations):
            samples = self._sample(self.noise_sigma)
            returns = self._score(objective, samples)  # (N,)
            # Subtracting the max first keeps an all-invalid batch finite (uniform weights).
            weights = torch.softmax((returns - returns.max()) / self.temperature, dim=0)
            new_mean = (weights @ flat).view_as(self._mean)  # (H, A)
            self._mean.lerp_(new_mean, 1.0 - self.momentum)
        plan = self._mean.clone()
        self._shift(plan)
        return plan


class CEMOptimizer(_SamplingOptimizer):
    """Cross-entropy method over action sequences, with momentum and a minimum std.

    Each iteration samples ``num_samples`` Gaussian sequences around the mean (the mean itself
    is one of them), clamps them to the bounds, keeps the ``num_elites`` best, and moves the
    mean and std towards the elites' mean and std (``momentum`` is the weight kept on the old
    values). The std restarts from ``noise_sigma`` at every call; the mean warm-starts from the
    shifted previous plan.

    Args:
        horizon, action_dim, low, high, num_samples, iterations, seed, device: as in
            :class:`MPPIOptimizer`.
        num_elites: number of best samples that define the new distribution.
        noise_sigma: initial std, scalar or ``(A,)``; default a quarter of the action range.
        momentum: weight kept on the previous mean and std (mbrl-lib's ``alpha``).
        min_std: floor of the std, so the search never collapses completely.
        return_best: return the best sequence seen in this call instead of the final mean.

    Example:
        >>> import torch
        >>> opt = CEMOptimizer(horizon=5, action_dim=1, low=-1.0, high=1.0, num_samples=64,
        ...                    num_elites=8, iterations=3)
        >>> plan = opt.optimize(lambda a: -((a - 0.5) ** 2).sum(dim=(1, 2)))
        >>> bool((plan - 0.5).abs().max() < 0.3)
        True
    """

    _setting_names = _SamplingOptimizer._setting_names + ("num_elites", "min_std", "return_best")
    _default_sigma_fraction = 0.25

    def __init__(
        self,
        horizon: int,
        action_dim: int,
        low: float | Sequence[float] | Tensor,
        high: float | Sequence[float] | Tensor,
        num_samples: int = 256,
        num_elites: int = 32,
        noise_sigma: float | Sequence[float] | Tensor | None = None,
        iterations: int = 4,
        momentum: float = 0.1,
        min_std: float = 0.05,
        return_best: bool = False,
        seed: int = 0,
        device: torch.device | str | None = None,
    ) -> None:
        if not 1 <= num_elites <= num_samples:
            raise ValueError(f"num_elites must be in [1, num_samples], got {num_elites}")
        if min_std < 0:
            raise ValueError(f"min_std must be >= 0, got {min_std}")
        self.num_elites, self.min_std, self.return_best = (
            int(num_elites),
            float(min_std),
            return_best,
        )
        super().__init__(
            horizon=horizon,
            action_dim=action_dim,
            low=low,
            high=high,
            num_samples=num_samples,
            noise_sigma=noise_sigma,
            iterations=iterations,
            momentum=momentum,
            seed=seed,
            device=device,
        )
        self._std = torch.empty_like(self._mean)  # (H, A)
        self._best = torch.empty_like(self._mean)  # (H, A)
        self._best_return = torch.empty((), device=self.device)

    @torch.no_grad()
    def optimize(self, objective: Objective) -> Tensor:
        self._std.copy_(self.noise_sigma.expand_as(self._std))
        self._best.copy_(self._mean)
        self._best_return.fill_(self._worst)
        for _ in range(self.iterations):
            samples = self._sample(self._std)
            returns = self._score(objective, samples)  # (N,)
            top, idx = torch.topk(returns, self.num_elites, sorted=True)
            elites = samples[idx]  # (K, H, A)
            # Track the best sequence without a host sync (no Python `if` on tensors).
            better = top[0] > self._best_return
            self._best.copy_(torch.where(better, elites[0], self._best))
            self._best_return.copy_(torch.maximum(top[0], self._best_return))
            self._mean.lerp_(elites.mean(dim=0), 1.0 - self.momentum)
            self._std.lerp_(elites.std(dim=0, correction=0), 1.0 - self.momentum)
            self._std.clamp_(min=self.min_std)
        plan = self._best.clone() if self.return_best else self._mean.clone()
        self._shift(plan)
        return plan
