"""Per-dimension normalization of observations, actions and one-step deltas."""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDictBase
from torch import Tensor, nn

from tdm_mbrl.data import MASK_KEY, EpisodeStore


def _masked_stats(x: Tensor, mask: Tensor | None, eps: float) -> tuple[Tensor, Tensor]:
    x = x.reshape(-1, x.shape[-1]).double()
    if mask is not None:
        x = x[mask.reshape(-1)]
    if x.shape[0] == 0:
        raise ValueError("cannot fit a Normalizer on an empty dataset")
    mean = x.mean(0)
    # A floor on std keeps constant dimensions (e.g. one-hot columns never used) finite.
    std = x.std(0, unbiased=False).clamp_min(eps)
    return mean.float(), std.float()


class Normalizer(nn.Module):
    """Mean/std normalizer for observations, actions and deltas ``x_{t+1} - x_t``.

    Statistics live in buffers, so they travel with the model's ``state_dict`` and device.

    Models read their inputs through :meth:`norm_input`, which zeroes the dimensions the
    dynamics cannot depend on (``invariant_obs``: HalfCheetah's absolute x position), so a
    model never sees them, only predicts their change. The k-step loss and the evaluation
    still score every dimension, through :meth:`norm_obs`.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"observation": torch.randn(4, 10, 3), "action": torch.randn(4, 10, 1),
        ...                  ("next", "observation"): torch.randn(4, 10, 3)}, batch_size=[4, 10])
        >>> norm = Normalizer.fit(td)
        >>> norm.norm_obs(td["observation"]).shape
        torch.Size([4, 10, 3])
    """

    def __init__(self, obs_dim: int, action_dim: int, invariant_obs: tuple[int, ...] = ()) -> None:
        super().__init__()
        for name, dim in (("obs", obs_dim), ("act", action_dim), ("delta", obs_dim)):
            self.register_buffer(f"{name}_mean", torch.zeros(dim))
            self.register_buffer(f"{name}_std", torch.ones(dim))
        self.register_buffer("obs_keep", torch.ones(obs_dim))  # 0: a dim models never see
        self.set_invariant(invariant_obs)

    def set_invariant(self, invariant_obs: tuple[int, ...] | list[int]) -> None:
        """Hide the absolute value of these observation dimensions from the model's input."""
        dims = [int(i) for i in invariant_obs]
        bad = [i for i in dims if not 0 <= i < self.obs_keep.shape[0]]
        if bad:
            raise ValueError(
                f"invariant_obs {bad} out of range for obs_dim {self.obs_keep.shape[0]}"
            )
        self.obs_keep.fill_(1.0)
        self.obs_keep[dims] = 0.0

    @property
    def invariant_obs(self) -> tuple[int, ...]:
        return tuple(int(i) for i in (self.obs_keep == 0).nonzero().flatten())

    @classmethod
    def fit(
        cls, td: TensorDictBase, eps: float = 1e-6, invariant_obs: tuple[int, ...] = ()
    ) -> Normalizer:
        """Fit on a dataset TensorDict ``[N, T]`` (use the training split only)."""
        obs, act, nxt = td["observation"], td["action"], td["next", "observation"]
        mask = td.get(MASK_KEY, None)
        norm = cls(obs.shape[-1], act.shape[-1], invariant_obs)
        for name, x in (("obs", obs), ("act", act), ("delta", nxt - obs)):
            if not torch.isfinite(x).all():
                raise ValueError(f"cannot fit a Normalizer: {name} data contains NaN or inf")
            mean, std = _masked_stats(x, mask, eps)
            getattr(norm, f"{name}_mean").copy_(mean)
            getattr(norm, f"{name}_std").copy_(std)
        return norm

    def norm_obs(self, x: Tensor) -> Tensor:
        return (x - self.obs_mean) / self.obs_std

    def norm_input(self, x: Tensor) -> Tensor:
        """:meth:`norm_obs` with the invariant dimensions zeroed: what a model reads."""
        return self.norm_obs(x) * self.obs_keep

    def norm_act(self, u: Tensor) -> Tensor:
        return (u - self.act_mean) / self.act_std

    def norm_delta(self, d: Tensor) -> Tensor:
        return (d - self.delta_mean) / self.delta_std

    def denorm_delta(self, d: Tensor) -> Tensor:
        return d * self.delta_std + self.delta_mean


def fit_normalizer(
    store: EpisodeStore, episodes: np.ndarray | None = None, eps: float = 1e-6
) -> Normalizer:
    """A :class:`Normalizer` fitted on ``episodes`` of ``store`` (default:
    all; pass the training split only). Reads the steps in blocks, so memory stays bounded.
    The store's ``invariant_obs`` (its task's, recorded by ``collect``) are hidden from the
    model's input."""
    ids = np.arange(store.num_episodes) if episodes is None else np.asarray(episodes)
    if isinstance(store, TensorDictBase):
        raise ValueError(
            "fit_normalizer takes an EpisodeStore; use Normalizer.fit for a TensorDict"
        )
    if ids.size == 0:
        raise ValueError("cannot fit a Normalizer on an empty dataset")
    # Dimensions the dynamics do not depend on, as the task that collected the data says.
    norm = Normalizer(
        store.obs_dim, store.action_dim, store.meta["identity"].get("invariant_obs", ())
    )
    sums: dict[str, list] = {}
    block = 1 << 18
    for rows in store.subset(ids)._row_blocks(block):
        td = store._steps(rows, ("observation", "action", ("next", "observation")))
        obs, nxt = td.get("observation").double(), td.get(("next", "observation")).double()
        for name, x in (("obs", obs), ("act", td.get("action").double()), ("delta", nxt - obs)):
            if not bool(torch.isfinite(x).all()):
                raise ValueError(f"cannot fit a Normalizer: {name} data contains NaN or inf")
            acc = sums.setdefault(name, [0, 0.0, 0.0])
            acc[0] += x.shape[0]
            acc[1] = acc[1] + x.sum(0)
            acc[2] = acc[2] + (x * x).sum(0)
    for name, (count, s1, s2) in sums.items():
        mean = s1 / count
        std = (s2 / count - mean * mean).clamp_min(0.0).sqrt().clamp_min(eps)
        getattr(norm, f"{name}_mean").copy_(mean.float())
        getattr(norm, f"{name}_std").copy_(std.float())
    return norm
