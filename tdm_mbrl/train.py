"""Training loop for world models on an episode store or a TorchRL replay buffer: AdamW,
warmup + cosine decay, validation, resumable checkpoints in the one checkpoint format.

Under ``torchrun`` the loop is data-parallel (:mod:`tdm_mbrl.distributed`): on both data paths
every rank draws the same global batch and keeps its own contiguous share of it, so the union
of the ranks' windows is the one-process batch of that step. Where that makes a step equal to
the one-process step, and where only close, is said in :func:`train_world_model`.
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from torch.nn.parallel import DistributedDataParallel
from torchrl.record.loggers import CSVLogger, Logger
from tqdm.auto import tqdm

from tdm_mbrl import distributed
from tdm_mbrl.data import MASK_KEY, EpisodeStore
from tdm_mbrl.dynamics import DynamicsModel, load_checkpoint
from tdm_mbrl.heads import REWARD_KEY, TERMINATED_KEY
from tdm_mbrl.loss import WorldModelLoss, check_loss
from tdm_mbrl.normalizer import Normalizer, fit_normalizer


@dataclass
class TrainConfig:
    steps: int = 3000  # optimizer steps
    batch_size: int = 64  # windows per step
    window: int | None = None  # steps per window; None: the model's context_length
    lr: float = 1e-3  # peak learning rate
    # Floor of the cosine decay; None: no decay, the lr holds at lr after the warm-up (the
    # paper's and mbrl-lib's presets), whatever lr is set to.
    min_lr: float | None = 1e-5
    warmup_steps: int = 100  # linear warm-up from 0 to lr
    weight_decay: float = 1e-4  # AdamW's, on the weight matrices
    betas: tuple[float, float] = (0.9, 0.95)  # AdamW's
    grad_clip: float = 1.0  # max gradient norm; 0 disables clipping
    kstep: int = 0  # extra k-step open-loop loss over the end of each window; 0 disables
    kstep_weight: float = 1.0
    loss: str = "mse"  # "mse" or "smooth_l1" on the normalized next-state delta
    val_fraction: float = 0.05  # held-out episodes when no val_data is given
    val_every: int = 250
    val_windows: int = 512  # fixed validation windows, drawn once
    checkpoint_dir: str | None = None  # best.pt and last.pt are written here
    resume: bool = False  # continue from checkpoint_dir/last.pt when it exists
    seed: int = 0
    device: str | None = None  # None: train on the model's own device
    bf16: bool = False  # bfloat16 autocast for the forward pass
    fit_normalizer: bool = True  # fit the model's normalizer on the training split
    keep: str = "last"  # weights the model keeps: "last" step or "best" validation loss
    tag_weights: dict[int, float] | None = None  # sampling weight per episode tag (data mix)
    log_dir: str | None = None  # CSV logs (TorchRL CSVLogger) go here, unless a logger is given
    progress: bool = True
    # Early stopping: stop after this many validations in a row (every val_every steps) in
    # which no member's validation loss improved; None: run all steps. Use with keep="best".
    patience: int | None = None
    min_improvement: float = 0.01  # relative drop that counts as an improvement (mbrl-lib's)

    def __post_init__(self) -> None:
        # A floor above the peak would make the "decay" climb to min_lr, silently.
        if self.min_lr is not None and self.min_lr > self.lr:
            raise ValueError(
                f"TrainConfig: min_lr={self.min_lr:g} is above lr={self.lr:g}; the cosine "
                "schedule would climb from lr to min_lr (min_lr=None holds the lr constant)"
            )

    @property
    def floor_lr(self) -> float:
        """The lr at the end of the schedule: ``min_lr``, or ``lr`` itself for a constant one.

        Example:
            >>> TrainConfig(lr=1e-3, min_lr=None).floor_lr, TrainConfig(lr=1e-3).floor_lr
            (0.001, 1e-05)
        """
        return self.lr if self.min_lr is None else self.min_lr

    @staticmethod
    def schedule(steps: int) -> dict[str, int]:
        """``steps`` optimizer steps with warm-up (a tenth, at most 100 steps) and validation
        (ten times a run) scaled to them, as keyword arguments.

        Example:
            >>> TrainConfig(**TrainConfig.schedule(3000)).val_every
            300
        """
        return {
            "steps": steps,
            "warmup_steps": min(100, steps // 10),
            "val_every": max(1, steps // 10),
        }

    @classmethod
    def paper(cls, **overrides: object) -> TrainConfig:
        """TransDynaMo's published setting: AdamW at lr 0.1, weight decay 1e-4, 600 steps of
        64 whole trajectories, and a scheduler stepped every iteration.

        The paper names no scheduler. Its code base is Decision Transformer's, whose
        ``LambdaLR(lambda s: min((s + 1) / warmup, 1))`` warms up linearly over 10,000 steps
        and then holds the lr: that is this preset (``min_lr=None`` holds it). Over 600 steps
        the lr then climbs from 1e-5 to 6e-3 and never reaches 0.1;
        ``paper(warmup_steps=0)`` is the constant lr 0.1 that the table alone suggests.

        Example:
            >>> cfg = TrainConfig.paper()
            >>> round(lr_at(0, cfg), 6), round(lr_at(599, cfg), 6)
            (1e-05, 0.006)
        """
        base = cls(
            steps=600,
            batch_size=64,
            lr=0.1,
            min_lr=None,
            warmup_steps=10_000,
            weight_decay=1e-4,
            betas=(0.9, 0.999),
            grad_clip=0.0,
        )
        return replace(base, **overrides)

    @classmethod
    def mbrl_lib_pets(cls, setting: str = "cartpole", **overrides: object) -> TrainConfig:
        """mbrl-lib's training of PETS's ensemble (``setting``: a key of
        :data:`MBRL_LIB_PETS`, the lr, weight decay and batch of transitions of its
        ``pets_<setting>.yaml``): the Gaussian NLL on one-step windows, Adam's betas at a
        constant lr (no warm-up, no decay), no gradient clipping, and early stopping on the
        validation loss (patience 5 validations, 1 % relative), keeping the best weights.

        Differences that remain: the weight decay is AdamW's decoupled decay on the weight
        matrices (``configure_optimizers``), mbrl-lib's is Adam's L2 term on every
        parameter; mbrl-lib validates once per epoch and counts its patience in epochs,
        this counts validations (every ``val_every`` steps).

        Example:
            >>> cfg = TrainConfig.mbrl_lib_pets("halfcheetah", steps=4000)
            >>> cfg.lr, cfg.weight_decay, cfg.batch_size, lr_at(3999, cfg) == cfg.lr
            (0.00028, 0.0001, 32, True)
        """
        if setting not in MBRL_LIB_PETS:
            raise ValueError(f"unknown setting {setting!r}; known: {', '.join(MBRL_LIB_PETS)}")
        own = MBRL_LIB_PETS[setting]
        base = cls(
            batch_size=own["batch_size"],
            window=1,
            lr=own["lr"],
            min_lr=None,
            warmup_steps=0,
            weight_decay=own["weight_decay"],
            betas=(0.9, 0.999),
            grad_clip=0.0,
            loss="gaussian_nll",
            val_windows=4096,  # one-step windows: 4096 held-out transitions
            keep="best",
            patience=5,
        )
        return replace(base, **overrides)


#: mbrl-lib's PETS model training per ``conf/overrides/pets_<name>.yaml``: ``model_lr``,
#: ``model_wd`` and ``model_batch_size`` (transitions).
MBRL_LIB_PETS: dict[str, dict[str, float]] = {
    "cartpole": {"lr": 7.5e-4, "weight_decay": 3e-5, "batch_size": 256},
    "halfcheetah": {"lr": 2.8e-4, "weight_decay": 1e-4, "batch_size": 32},
    "mppi_halfcheetah": {"lr": 2e-4, "weight_decay": 3e-5, "batch_size": 32},
}


class TrainingInterrupted(KeyboardInterrupt):
    """A Ctrl-C (KeyboardInterrupt) in :func:`train_world_model`'s loop, saying where it stopped.

    It is a KeyboardInterrupt, so code that handles one handles this one too.

    Attributes:
        step: optimizer steps done when it came.
        steps: the run's step budget (``cfg.steps``).
        checkpoint_step: the step of the ``last.pt`` that ``resume=True`` continues from
            (one is written every ``val_every`` steps), or None where there is none yet.

    Example:
        >>> err = TrainingInterrupted(312, 3000, 250)
        >>> isinstance(err, KeyboardInterrupt), str(err)
        (True, 'training interrupted at step 312 of 3000 (last.pt holds step 250)')
    """

    def __init__(self, step: int, steps: int, checkpoint_step: int | None) -> None:
        saved = (
            "no last.pt yet" if checkpoint_step is None else f"last.pt holds step {checkpoint_step}"
        )
        super().__init__(f"training interrupted at step {step} of {steps} ({saved})")
        self.step, self.steps, self.checkpoint_step = step, steps, checkpoint_step


#: Terminal steps below which a termination head's training data is too thin to learn from
#: (:func:`train_world_model` warns): a head that saw one terminal step in 49,746 learns
#: "never", and plans through it as if episodes never ended.
MIN_TERMINAL_STEPS = 50


def _warn_if_few_terminals(data: EpisodeStore) -> None:
    """Warn where a termination head's training steps hold fewer than
    :data:`MIN_TERMINAL_STEPS` terminal ones."""
    terminated = data._steps(data._rows(), (TERMINATED_KEY,)).get(TERMINATED_KEY)
    count = int(terminated.sum())
    if count >= MIN_TERMINAL_STEPS:
        return
    warnings.warn(
        f"train_world_model: the termination head sees only {count} terminal steps in the "
        f"{data.num_steps} training steps (fewer than {MIN_TERMINAL_STEPS}), too few to learn "
        "when an episode ends; collect more trajectories, or use another collection policy "
        "that reaches the terminal states more often",
        stacklevel=4,
    )


def lr_at(step: int, cfg: TrainConfig) -> float:
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    span = max(1, cfg.steps - cfg.warmup_steps)
    progress = min(1.0, (step - cfg.warmup_steps) / span)
    floor = cfg.floor_lr
    return floor + 0.5 * (cfg.lr - floor) * (1.0 + math.cos(math.pi * progress))


def _slice_len(buffer: Any) -> int:
    sampler = getattr(buffer, "sampler", None)
    slice_len = getattr(sampler, "slice_len", None)
    if not slice_len:
        raise ValueError(
            "a ReplayBuffer trains the world model only with a SliceSampler(slice_len=...)"
        )
    return int(slice_len)


#: What a training window needs from the store (the mask is added by the sampler).
_TRAIN_KEYS = ("observation", "action", ("next", "observation"))


def _train_keys(model: DynamicsModel) -> tuple:
    """:data:`_TRAIN_KEYS`, plus the reward and termination of a model with learned heads."""
    heads = model.heads
    if heads is None:
        return _TRAIN_KEYS
    return (
        _TRAIN_KEYS + (REWARD_KEY,) * heads.has_reward + (TERMINATED_KEY,) * heads.has_termination
    )


class _Windows:
    """Training windows ``[B, L]`` from an :class:`EpisodeStore` or a TorchRL ``ReplayBuffer``."""

    def __init__(self, data: Any, length: int, cfg: TrainConfig, keys: tuple = _TRAIN_KEYS) -> None:
        self.data, self.length, self.cfg, self.keys = data, length, cfg, keys
        if isinstance(data, EpisodeStore):
            if data.num_episodes == 0:
                raise ValueError("the episode store is empty")
            return
        if not hasattr(data, "sample"):
            raise ValueError(
                "train_world_model takes an EpisodeStore or a TorchRL ReplayBuffer, got "
                f"{type(data).__name__}"
            )
        if _slice_len(data) != length:
            raise ValueError(
                f"the ReplayBuffer's SliceSampler has slice_len={_slice_len(data)}, the training "
                f"window is {length} steps"
            )

    def sample(
        self, batch_size: int, generator: torch.Generator, shard: tuple[int, int] | None = None
    ) -> TensorDictBase:
        """``batch_size`` windows ``[B, L]`` drawn with ``generator``; with ``shard=(rank,
        world)`` the same ``batch_size`` windows are drawn and only this rank's contiguous
        ``batch_size // world`` of them are returned (rank r takes windows r*B/W to
        (r+1)*B/W), so the ranks together hold the batch that one process draws."""
        if isinstance(self.data, EpisodeStore):
            return self.data.sample_windows(
                batch_size,
                self.length,
                generator,
                tag_weights=self.cfg.tag_weights,
                keys=self.keys,
                shard=shard,
            )
        part = slice(None) if shard is None else _share(batch_size, *shard)
        steps = _draw(self.data, batch_size * self.length, generator)
        if steps.numel() != batch_size * self.length:
            raise ValueError(
                f"the ReplayBuffer gave {steps.numel()} steps for {batch_size} windows of "
                f"{self.length}: its SliceSampler must return whole windows "
                "(strict_length=True, or pad_output=True)"
            )
        # Every rank reads the whole global batch from storage (buffer.sample does, and the
        # SliceSampler reads it too for its info); only its share goes on to the model.
        return steps.reshape(batch_size, self.length)[part]


def _share(batch_size: int, rank: int, world: int) -> slice:
    """Rank ``rank``'s contiguous share of a global batch of ``batch_size`` windows, the split
    :meth:`EpisodeStore.sample_windows` makes with ``shard``."""
    if batch_size % world or not 0 <= rank < world:
        raise ValueError(f"batch_size {batch_size} does not split into {world} shards")
    return slice(rank * batch_size // world, (rank + 1) * batch_size // world)


def _draw(buffer: Any, steps: int, generator: torch.Generator) -> TensorDictBase:
    """``steps`` steps from a TorchRL replay buffer (``buffer.sample(steps)``, with its sampler,
    storage, collate and transforms), its randomness taken from ``generator``.

    TorchRL's ``set_rng`` hands the buffer a generator seeded from ``generator`` for this one
    draw, on the storage's device (the SliceSampler draws where its storage lives), and the
    buffer's own generator is put back afterwards. So the draw depends only on ``generator``:
    identical on every rank that holds the same generator state, unaffected by other users of
    the global RNG (dropout), and resumed with ``generator``'s saved state. The buffer's own
    batch size is not used: the caller says how many steps it draws.
    """
    device = getattr(buffer.storage, "device", None)
    device = device if isinstance(device, torch.device) else torch.device("cpu")
    seed = int(torch.randint(2**62, (), generator=generator))
    own = getattr(buffer, "_rng", None)  # TorchRL has set_rng but no public getter
    buffer.set_rng(torch.Generator(device).manual_seed(seed))
    try:
        with warnings.catch_warnings():
            # TorchRL warns once when the size asked differs from the buffer's own batch
            # size; here the loop sets it on purpose (training and validation batches).
            warnings.filterwarnings("ignore", message="Got conflicting batch_sizes")
            return buffer.sample(steps)
    finally:
        buffer.set_rng(own)


#: Steps a replay buffer's normalizer is fitted on (drawn as training draws them).
NORMALIZER_FIT_STEPS = 1 << 16


def _fit_window_to_episodes(length: int, data: Any, val_data: Any, cfg: TrainConfig) -> int:
    """``length``, or the longest episode of the training and validation stores where every
    episode is shorter, with a warning.

    A window longer than every episode holds that whole episode and padding that no loss or
    attention sees (masked, positions counted from the first real step), so the shorter
    window trains on the same steps, with the same draws, at a fraction of the cost (a context
    of 500 on 200-step episodes cost 2.5x the compute). Clipping rather than refusing keeps
    the model's context as configured (it may plan over longer real histories); the warning
    says what it then never saw in training.
    """
    stores = (data, val_data)
    if not all(isinstance(d, EpisodeStore) and d.num_episodes for d in stores):
        return length  # a replay buffer (its SliceSampler fixes the window), or no episodes
    longest = max(int(d.lengths.max()) for d in stores)
    if length <= longest:
        return length
    what = f"window={cfg.window}" if cfg.window else "the model's context_length"
    warnings.warn(
        f"train_world_model: {what} ({length} steps) is longer than every episode (at most "
        f"{longest} steps); training on windows of {longest} instead, the same steps without "
        f"the padding, {length / longest:.1f}x less compute. The model never sees more than "
        f"{longest} steps of history in training: context_length={longest} would say so",
        stacklevel=4,
    )
    return longest


def _unfitted(model: DynamicsModel) -> bool:
    """Whether the model's normalizer still holds its initial identity statistics."""
    norm = getattr(model, "normalizer", None)
    if norm is None:
        return False
    return all(
        bool((getattr(norm, f"{name}_mean") == 0).all())
        and bool((getattr(norm, f"{name}_std") == 1).all())
        for name in ("obs", "act", "delta")
    )


def _fit_on_buffer(model: DynamicsModel, windows: _Windows, seed: int) -> None:
    """Fit the model's normalizer (and a reward head's statistics) on about
    :data:`NORMALIZER_FIT_STEPS` steps drawn from a replay buffer through its sampler and
    transforms, with a generator of their own (seeded from ``seed``), so that the training
    generator's draws stay those of a run given a fitted model."""
    count = max(1, NORMALIZER_FIT_STEPS // windows.length)
    sample = windows.sample(count, torch.Generator().manual_seed(seed + 2))
    for key in ("observation", "action", ("next", "observation")):
        if key not in sample.keys(include_nested=True):
            raise ValueError(
                f"cannot fit the normalizer on the ReplayBuffer: its samples have no {key!r}; "
                "fit model.normalizer yourself and set fit_normalizer=False"
            )
    norm = Normalizer.fit(sample, invariant_obs=model.normalizer.invariant_obs)
    model.normalizer.load_state_dict(norm.state_dict())
    heads = model.heads
    if heads is not None and heads.has_reward:
        r = sample.get(REWARD_KEY).reshape(-1).double()
        mask = sample.get(MASK_KEY, None)
        if mask is not None:
            r = r[mask.reshape(-1).bool()]
        heads.reward_mean.copy_(r.mean().reshape(1))
        heads.reward_std.copy_(r.std(unbiased=False).clamp_min(1e-6).reshape(1))


#: TrainConfig fields a resumed run may change: the step budget (to train on) and where and
#: how it runs. Everything else must match the run that wrote last.pt.
_RESUME_FREE = ("steps", "resume", "progress", "checkpoint_dir", "log_dir", "device")


def _run_identity(cfg: TrainConfig, data: Any) -> dict:
    config = {k: v for k, v in asdict(cfg).items() if k not in _RESUME_FREE}
    return {"config": config, "data": data.identity() if isinstance(data, EpisodeStore) else None}


def _global_mean(loss: torch.Tensor, world: int) -> float:
    """The loss averaged over ranks (the global batch's loss), as a float on every rank."""
    if world > 1:
        loss = loss.clone()
        torch.distributed.all_reduce(loss)
        loss /= world
    return loss.item()


def _member_means(per_step: torch.Tensor, windows: TensorDictBase) -> torch.Tensor:
    """Each member's mean over the real steps of a batch, ``(E,)`` (``(1,)`` for a single
    model), from :class:`WorldModelLoss`'s ``reduction="none"`` losses ``([E,] B, T)``, whose
    padded steps are zero: the terms whose sum is the loss's ``"mean"``."""
    mask = windows.get(MASK_KEY, None)
    count = per_step.new_tensor(per_step.shape[-2:].numel()) if mask is None else mask.sum()
    count = count.to(per_step.dtype).clamp_min(1.0)
    return (per_step.sum((-2, -1)) / count).reshape(-1)


def _no_member_improved(history: dict, members: list[float], cfg: TrainConfig) -> bool:
    """Record one validation's member losses for early stopping; True when it ends
    ``cfg.patience`` validations in a row in which no member improved on its reference (its
    loss at its last improvement) by more than ``cfg.min_improvement``, relative."""
    history["member_val_loss"].append(members)
    reference = history["member_reference"] or [math.inf] * len(members)
    improved = [
        v < r * (1.0 - cfg.min_improvement) for v, r in zip(members, reference, strict=True)
    ]
    history["member_reference"] = [
        v if up else r for v, r, up in zip(members, reference, improved, strict=True)
    ]
    history["since_improved"] = 0 if any(improved) else history["since_improved"] + 1
    return history["since_improved"] >= cfg.patience


def validation_split(data: EpisodeStore, cfg: TrainConfig) -> tuple[EpisodeStore, EpisodeStore]:
    """The training and held-out episodes of a store when no ``val_data`` is given:
    ``val_fraction`` of the episodes (at least one, at most half), split with ``cfg.seed``."""
    if data.num_episodes < 2:
        raise ValueError(f"need at least 2 episodes to hold some out, got {data.num_episodes}")
    val_fraction = min(max(cfg.val_fraction, 1.0 / data.num_episodes), 0.5)
    return data.split((1.0 - val_fraction, val_fraction), seed=cfg.seed)


def train_world_model(
    model: DynamicsModel,
    data: EpisodeStore | Any,
    cfg: TrainConfig | None = None,
    val_data: EpisodeStore | Any | None = None,
    logger: Logger | None = None,
    window_weights: Callable[[TensorDictBase], torch.Tensor] | None = None,
) -> dict:
    """Train ``model`` on windows of whole episodes; returns the loss history.

    Args:
        model: any :class:`DynamicsModel` with ``predict_delta``, ``normalizer`` and
            ``configure_optimizers`` (the transformer, the MLP baseline).
        data: an :class:`~tdm_mbrl.data.EpisodeStore` (or a view of one, e.g. the training
            split), or a TorchRL ``ReplayBuffer`` with a ``SliceSampler(slice_len=window)``
            that returns whole windows (``strict_length=True``). Each step draws
            ``batch_size * window`` steps from it (``buffer.sample(n)``: its sampler,
            storage, collate and transforms; its own batch size is not used), the sampler's
            randomness coming from the training generator (seeded by ``cfg.seed``, saved in
            checkpoints) rather than the buffer's own generator.
        cfg: the :class:`TrainConfig`.
        val_data: held-out episodes (a store or view). Default: for a store, ``val_fraction``
            of its episodes are held out; for a replay buffer, validation windows are drawn
            from the same buffer (no held-out data: pass ``val_data`` to have some).
        logger: any TorchRL logger (``torchrl.record.loggers``: ``CSVLogger``,
            ``TensorboardLogger``, ``WandbLogger``...), given the config as hyperparameters and
            the scalars ``train_loss`` (every step) and ``val_loss`` (every ``val_every``) at
            the optimizer step. Default: a ``CSVLogger`` in ``cfg.log_dir`` when one is set,
            else no logging.
        window_weights: the per-step weights ``[B, T, E]`` of an ensemble's members (``[B,
            T, 1]`` for a single model) for a training batch (which then also carries
            ``"episode"``), set as the loss's ``member_weight`` entry; validation batches are
            never weighted. ``MLPEnsemble.fit`` and ``TransformerEnsemble.fit`` pass their
            members' bootstrap counts this way.

    The model's normalizer is fitted on the training data (``cfg.fit_normalizer``, the
    default): on a store, on all of its (training) steps; on a replay buffer, on
    :data:`NORMALIZER_FIT_STEPS` steps drawn through the buffer as training draws them (with a
    generator of its own, so the training draws do not change). With ``fit_normalizer=False``
    the normalizer is used as it is, and a warning says so where it was never fitted
    (identity statistics: the model would learn raw, unscaled deltas).

    Training windows have the model's own ``context_length`` unless ``cfg.window`` says
    otherwise, so training and evaluation see the same context; where every episode of a
    store is shorter, they are as long as its longest episode (the rest would be padding),
    with a warning. A Markov model
    (``context_length == 1``) may take longer windows: it predicts each step on its own.
    The loss is :class:`~tdm_mbrl.loss.WorldModelLoss` (the sum of its ``loss_*`` entries).

    A termination head trained on a store with fewer than :data:`MIN_TERMINAL_STEPS` terminal
    steps is warned about: it learns little more than "never" (a replay buffer's steps are not
    counted).

    The model keeps the weights of the last step (``cfg.keep="last"``) or is given back the
    weights of the best validation loss (``cfg.keep="best"``); ``history["kept"]`` says which.
    It stays on its device unless ``cfg.device`` names one.

    Early stopping (``cfg.patience``, off by default) uses the validations of ``val_every``.
    Each member of an ensemble (a single model is one member) is judged on its own
    validation loss: a member improves when its loss is more than ``cfg.min_improvement``
    (relative) below its reference, the loss of its last improvement (the first validation
    always improves), so slow gains add up until they count. Training stops at the first
    validation that ends ``patience`` validations in a row in which no member improved,
    as mbrl-lib's ``ModelTrainer`` stops. ``history["stopped_at"]`` is that step (None: it
    ran all ``cfg.steps``), and ``history["steps"]`` too; with ``keep="best"`` the model then
    holds the weights of the lowest validation loss (the sum over members: the whole ensemble
    at one step, as mbrl-lib keeps it). A stopped run that is resumed stays stopped.

    Under ``torchrun`` (``WORLD_SIZE`` > 1; the process group is joined here with
    :func:`tdm_mbrl.distributed.init_from_env` unless the caller did) the loss is wrapped in
    ``DistributedDataParallel``. ``batch_size`` is the global batch, and it must split evenly
    over the W ranks. Every rank draws the same global batch from the same generator state and
    keeps its own contiguous ``batch_size / W`` windows (rank r: windows r*B/W to
    (r+1)*B/W), so the ranks' windows together are the one-process batch of that step: from a
    store, every rank draws the same window positions and reads only its own; from a replay
    buffer, every rank's sampler draws the same ``batch_size * window`` steps (the training
    generator, not the global RNG, drives it) and the rank keeps its share. DDP then averages
    the ranks' gradients, and the logged loss is the average of the ranks' losses.

    - Exact (the one-process run, up to floating-point summation order): when no step of a
      window is masked (store episodes at least ``window`` steps long; a SliceSampler with
      ``strict_length=True`` and no mask entry in the data) and the model has no dropout.
      Then every rank's loss is a mean over the same number of steps, B/W windows times L, so
      the average of the ranks' means is the global mean and the averaged gradient is the
      one-process gradient.
    - Close, not equal: with padded windows (store episodes shorter than ``window``, or a
      ``("collector", "mask")`` with False entries) a rank's loss is the mean over its own
      ``n_r`` real steps, and ``n_r`` differs between ranks: the average of the ranks'
      means weighs a real step by ``1 / (W n_r)`` where the global mean weighs it by
      ``1 / sum(n_r)``. With dropout each rank draws masks for its own windows, so they are
      not the masks one process draws for the whole batch.

    Rank 0 alone shows progress, logs and writes checkpoints; every rank returns the same
    weights.
    """
    cfg = cfg or TrainConfig()
    data, val_data = _check_data(model, data, cfg, val_data)
    distributed.init_from_env()  # under torchrun: join its process group (else a no-op)
    rank, world = distributed.rank(), distributed.world_size()
    if world > 1 and cfg.batch_size % world:
        raise ValueError(f"batch_size {cfg.batch_size} must be a multiple of the {world} ranks")
    torch.manual_seed(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed)
    if cfg.device is not None:
        model.to(torch.device(cfg.device))
    ckpt_dir = Path(cfg.checkpoint_dir) if cfg.checkpoint_dir else None
    resuming = bool(cfg.resume and ckpt_dir is not None and (ckpt_dir / "last.pt").exists())
    length = _window_length(model, data, val_data, cfg)
    weighted = ("episode",) if window_weights is not None else ()  # what the weights read
    train_windows = _Windows(data, length, cfg, _train_keys(model) + weighted)
    if not resuming:  # a resumed run's statistics come back with its weights
        _fit_statistics(model, data, train_windows, cfg)
    losses = _losses(model, val_data, length, cfg)
    optimizer = model.configure_optimizers(cfg.weight_decay, cfg.lr, cfg.betas, model.device.type)
    run = _Run(
        model=model,
        cfg=cfg,
        identity=_run_identity(cfg, data),
        optimizer=optimizer,
        gen=gen,
        history=_new_history(cfg),
        rank=rank,
        world=world,
        device=model.device,
    )
    if resuming:
        _resume(run, ckpt_dir)
    step_loss = _data_parallel(losses.train, run.device, world)
    logger = _rank0_logger(logger, cfg, run.main)
    if ckpt_dir and run.main:
        ckpt_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    _train_loop(run, train_windows, step_loss, window_weights, losses, logger, ckpt_dir)
    return _finish(run, t0)


def _check_data(
    model: DynamicsModel, data: Any, cfg: TrainConfig, val_data: Any
) -> tuple[Any, Any]:
    """The training and validation data, after refusing settings and data the run cannot use.

    These checks need nothing but the arguments, so they come first: such a wrong call fails at
    once and leaves the model as it was. A store without ``val_data`` gives up ``val_fraction`` of its episodes to
    validation (:func:`validation_split`); a replay buffer without it validates on itself, as
    it holds no episodes to set aside.
    """
    check_loss(cfg.loss)
    if cfg.keep not in ("last", "best"):
        raise ValueError(f"keep must be 'last' or 'best', got {cfg.keep!r}")
    if isinstance(data, TensorDictBase):
        raise ValueError(
            "train_world_model takes an EpisodeStore or a TorchRL ReplayBuffer, not a "
            "TensorDict; wrap steps with EpisodeStore.in_memory(...).extend(td)"
        )
    if isinstance(data, EpisodeStore):
        for name, dim in (("observation", model.obs_dim), ("action", model.action_dim)):
            have = data.obs_dim if name == "observation" else data.action_dim
            if have != dim:
                raise ValueError(f"dataset {name!r} has dimension {have}, the model expects {dim}")
        if val_data is None:
            data, val_data = validation_split(data, cfg)
    elif val_data is None:
        val_data = data
    return data, val_data


def _window_length(model: DynamicsModel, data: Any, val_data: Any, cfg: TrainConfig) -> int:
    """Steps per training window: ``cfg.window`` or the model's context, so that training and
    evaluation see the same context, clipped to the longest episode where every one is shorter
    (:func:`_fit_window_to_episodes`). Only a Markov model (``context_length == 1``) may train
    on windows longer than its context: it predicts each step on its own."""
    length = cfg.window or model.context_length
    if length > model.context_length and model.context_length != 1:
        raise ValueError(
            f"window={length} is longer than the model's context_length={model.context_length}"
        )
    return _fit_window_to_episodes(length, data, val_data, cfg)


def _fit_statistics(model: DynamicsModel, data: Any, windows: _Windows, cfg: TrainConfig) -> None:
    """Fit the model's normalizer and reward statistics on the training split of a new run.

    Only the training split: statistics of held-out episodes would leak them into training. A
    store is read whole; a replay buffer is sampled through its own sampler and transforms
    (:func:`_fit_on_buffer`). With ``fit_normalizer=False`` the normalizer is the caller's, and
    an identity one is warned about (the model would learn raw deltas), as is a termination
    head with too few terminal steps to learn from.
    """
    if cfg.fit_normalizer:
        if isinstance(data, EpisodeStore):
            model.normalizer.load_state_dict(fit_normalizer(data).state_dict())
            if model.heads is not None:
                model.heads.fit_reward(data)
        else:
            _fit_on_buffer(model, windows, cfg.seed)
    elif _unfitted(model):
        warnings.warn(
            "train_world_model: the model's normalizer was never fitted (identity statistics) "
            "and fit_normalizer=False, so the model learns raw, unscaled deltas; fit it first "
            "(model.normalizer.load_state_dict(Normalizer.fit(steps).state_dict())) or leave "
            "fit_normalizer=True",
            stacklevel=3,
        )
    termination = model.heads is not None and model.heads.has_termination
    if termination and isinstance(data, EpisodeStore):
        _warn_if_few_terminals(data)


@dataclass
class _Losses:
    """The losses of a run and the fixed windows that its validations score.

    The validation windows are drawn once, from a generator of their own (seeded ``cfg.seed +
    1``), so that every validation of a run, a resumed one too, scores the same windows and
    the training draws do not depend on them. They are scored with the MSE whatever the
    training loss, so that runs with different losses compare; with early stopping, member by
    member too.
    """

    train: WorldModelLoss  # cfg.loss, with the k-step term
    val_windows: list[TensorDictBase]  # on the model's device
    val: WorldModelLoss  # always MSE
    members: WorldModelLoss | None  # per-step losses for early stopping; None without it


def _losses(model: DynamicsModel, val_data: Any, length: int, cfg: TrainConfig) -> _Losses:
    """The run's losses and its ``cfg.val_windows`` validation windows, in batches of at most
    256 (see :class:`_Losses`)."""
    val_gen = torch.Generator().manual_seed(cfg.seed + 1)
    val_windows = _Windows(val_data, length, cfg, _train_keys(model))
    batches = [
        val_windows.sample(min(256, cfg.val_windows), val_gen).to(model.device)
        for _ in range(max(1, cfg.val_windows // 256))
    ]
    train = WorldModelLoss(model, kstep=cfg.kstep, kstep_weight=cfg.kstep_weight, loss=cfg.loss)
    val = WorldModelLoss(model)
    stopping = cfg.patience is not None
    if stopping and cfg.patience < 1:
        raise ValueError(f"patience must be None or >= 1, got {cfg.patience}")
    members = WorldModelLoss(model, reduction="none") if stopping else None
    return _Losses(train, batches, val, members)


def _new_history(cfg: TrainConfig) -> dict:
    """The loss history of a new run. It is checkpointed whole, so the early-stopping state
    lives in it too and a resumed run stops where the uninterrupted one would."""
    history: dict = {
        "train_loss": [],
        "val_loss": [],
        "best_val": math.inf,
        "best_step": -1,
        "stopped_at": None,
    }
    if cfg.patience is not None:
        history |= {"member_val_loss": [], "member_reference": None, "since_improved": 0}
    return history


@dataclass
class _Run:
    """One training run's progress and the parts that make it.

    The optimizer, the generator, the step and the history are what ``last.pt`` saves, so a
    run resumed from it draws the same batches and takes the same steps as one that was never
    interrupted.
    """

    model: DynamicsModel
    cfg: TrainConfig
    identity: dict  # :func:`_run_identity`: what a run that resumes from last.pt must match
    optimizer: torch.optim.Optimizer
    gen: torch.Generator  # the training draws, seeded with cfg.seed
    history: dict
    rank: int
    world: int
    device: torch.device
    step: int = 0
    saved_step: int | None = None  # the step last.pt holds, once this run wrote or resumed one
    best_state: dict | None = None  # the weights of the best validation, with keep="best"
    tokens: int = 0  # training tokens over all ranks

    @property
    def main(self) -> bool:
        """Rank 0, the one that shows progress, logs and writes checkpoints."""
        return self.rank == 0

    @property
    def shard(self) -> tuple[int, int] | None:
        """This rank's share of every global batch, ``(rank, world)``; None in one process."""
        return (self.rank, self.world) if self.world > 1 else None

    def autocast(self) -> torch.autocast:
        """The forward passes' autocast: bfloat16 with ``cfg.bf16``, else off."""
        return torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.cfg.bf16)


def _resume(run: _Run, ckpt_dir: Path) -> None:
    """Continue the run that wrote ``ckpt_dir/last.pt``: its weights, optimizer, generator, step
    and history, and with ``keep="best"`` the best weights so far (a resumed run that finds no
    better ones gives those back, not its last). A checkpoint of other settings or other data
    is refused, naming what differs: continuing it would be neither run."""
    last_path = ckpt_dir / "last.pt"
    state = load_checkpoint(last_path, map_location=run.device)
    train_state = state["train_state"]
    saved = train_state.get("run")
    if saved is not None and saved != run.identity:
        differ = sorted(
            k for k in set(saved["config"]) | set(run.identity["config"])
            if saved["config"].get(k) != run.identity["config"].get(k)
        ) + (["data"] if saved["data"] != run.identity["data"] else [])  # fmt: skip
        raise ValueError(
            f"cannot resume from {last_path}: it is another run (differs in "
            f"{', '.join(differ)}); use a new checkpoint_dir or resume=False"
        )
    run.model.load_state_dict(state["state_dict"])
    run.optimizer.load_state_dict(train_state["optimizer"])
    run.gen.set_state(train_state["generator"])
    run.step = run.saved_step = int(train_state["step"])
    run.history = train_state["history"]
    best_path = ckpt_dir / "best.pt"
    if run.cfg.keep == "best" and best_path.exists():
        run.best_state = load_checkpoint(best_path, map_location=run.device)["state_dict"]


def _data_parallel(loss: WorldModelLoss, device: torch.device, world: int) -> torch.nn.Module:
    """The module a training step calls: the loss itself in one process; under ``torchrun``
    the loss wrapped in ``DistributedDataParallel`` (its forward runs the model), so that
    backward averages the gradients over the ranks, and every rank starts from rank 0's
    weights."""
    if world <= 1:
        return loss
    ids = None  # CPU: gloo, no device ids
    if device.type == "cuda":
        ids = [device.index if device.index is not None else torch.cuda.current_device()]
    return DistributedDataParallel(loss, device_ids=ids)


def _rank0_logger(logger: Logger | None, cfg: TrainConfig, main: bool) -> Logger | None:
    """The run's logger, given the config as hyperparameters: the caller's, or a ``CSVLogger``
    in ``cfg.log_dir``. None on every rank but rank 0, so a data-parallel run logs once."""
    if not main:
        return None
    if logger is None and cfg.log_dir:
        logger = CSVLogger(exp_name="train", log_dir=cfg.log_dir)
    if logger is not None:
        logger.log_hparams({k: str(v) for k, v in asdict(cfg).items()})
    return logger


def _train_loop(
    run: _Run,
    windows: _Windows,
    step_loss: torch.nn.Module,
    window_weights: Callable[[TensorDictBase], torch.Tensor] | None,
    losses: _Losses,
    logger: Logger | None,
    ckpt_dir: Path | None,
) -> None:
    """Optimizer steps up to ``cfg.steps`` (or an early stop), validating and checkpointing every
    ``val_every`` steps and at the last. A Ctrl-C becomes :class:`TrainingInterrupted`, which
    says which step ``last.pt`` holds, the one a resumed run continues from."""
    cfg = run.cfg
    run.model.train()
    bar = tqdm(
        total=cfg.steps,
        initial=run.step,
        disable=not (cfg.progress and run.main),
        desc="train",
        dynamic_ncols=True,
    )
    try:
        while run.step < cfg.steps and run.history.get("stopped_at") is None:
            batch = windows.sample(cfg.batch_size, run.gen, run.shard).to(run.device)
            if window_weights is not None:
                batch.set(losses.train.tensor_keys.member_weight, window_weights(batch))
            loss_value = _optimizer_step(run, step_loss, batch)
            run.history["train_loss"].append((run.step, loss_value))
            if logger is not None:
                logger.log_scalar("train_loss", loss_value, run.step)
            bar.update(1)
            if run.step % cfg.val_every == 0 or run.step == cfg.steps:
                val = _validate(run, losses, logger)
                bar.set_postfix(loss=f"{loss_value:.2e}", val=f"{val:.2e}")
                _checkpoint(run, val, ckpt_dir)
    except KeyboardInterrupt:
        # Ctrl-C: say where the run stopped and where a resumed run continues from.
        bar.close()
        raise TrainingInterrupted(run.step, cfg.steps, run.saved_step) from None
    bar.close()


def _optimizer_step(run: _Run, step_loss: torch.nn.Module, batch: TensorDictBase) -> float:
    """One optimizer step on ``batch`` at the scheduled lr (:func:`lr_at`), with gradient
    clipping; returns the loss averaged over the ranks. A non-finite loss stops the run at
    once: every step after it would train on NaN."""
    cfg, model, optimizer = run.cfg, run.model, run.optimizer
    for group in optimizer.param_groups:
        group["lr"] = lr_at(run.step, cfg)
    with run.autocast():
        losses = step_loss(batch)
        loss = sum(v for k, v in losses.items() if k.startswith("loss_"))
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    if cfg.grad_clip > 0:
        clip = getattr(model, "clip_grad_norm_", None)  # an ensemble clips each member
        if clip is not None:
            clip(cfg.grad_clip)
        else:
            torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
    optimizer.step()
    run.step += 1
    run.tokens += batch.numel() * run.world
    loss_value = _global_mean(loss.detach(), run.world)
    if not math.isfinite(loss_value):
        raise FloatingPointError(f"training loss became {loss_value} at step {run.step}; lower lr")
    return loss_value


def _validate(run: _Run, losses: _Losses, logger: Logger | None) -> float:
    """The validation loss at this step, recorded and logged. With early stopping each member is
    scored too, and ``history["stopped_at"]`` is set where no member has improved in
    ``cfg.patience`` validations (:func:`_no_member_improved`), which ends the loop."""
    cfg, model, history = run.cfg, run.model, run.history
    model.eval()
    with torch.no_grad(), run.autocast():
        if losses.members is not None:
            per = torch.stack(
                [
                    _member_means(losses.members(w)["loss_world_model"], w)
                    for w in losses.val_windows
                ]
            ).mean(0)
        else:
            values = [losses.val(w)["loss_world_model"].item() for w in losses.val_windows]
    model.train()
    if losses.members is not None:
        members = per.double().tolist()
        val = float(sum(members))  # the sum over members: the whole ensemble at this step
        if _no_member_improved(history, members, cfg) and run.step < cfg.steps:
            history["stopped_at"] = run.step
    else:
        val = float(sum(values) / len(values))
    history["val_loss"].append((run.step, val))
    if logger is not None:
        logger.log_scalar("val_loss", val, run.step)
    return val


def _checkpoint(run: _Run, val: float, ckpt_dir: Path | None) -> None:
    """Keep the best weights (in memory with ``keep="best"``, and as ``best.pt``) and write
    ``last.pt``, everything a resumed run needs. Rank 0 writes; every rank then waits for it,
    so that no rank runs ahead of a checkpoint it could resume from."""
    history, step = run.history, run.step
    writes = ckpt_dir is not None and run.main
    if val < history["best_val"]:
        history["best_val"], history["best_step"] = val, step
        if run.cfg.keep == "best":
            run.best_state = {k: v.detach().clone() for k, v in run.model.state_dict().items()}
        if writes:
            run.model.save(ckpt_dir / "best.pt", step=step, val_loss=val)
    if writes:
        train_state = {
            "optimizer": run.optimizer.state_dict(),
            "generator": run.gen.get_state(),
            "step": step,
            "history": history,
            "run": run.identity,
        }
        run.model.save(ckpt_dir / "last.pt", train_state=train_state, step=step)
    distributed.barrier()
    if ckpt_dir:
        run.saved_step = step  # what last.pt holds now, on every rank


def _finish(run: _Run, t0: float) -> dict:
    """The history, with the steps taken, the time and the throughput, after giving the model
    the weights it keeps (the best validation's with ``keep="best"``) and saying where an early
    stop came."""
    cfg, history = run.cfg, run.history
    if run.main and history.get("stopped_at") is not None and cfg.progress:
        print(
            f"train: stopped early at step {history['stopped_at']} of {cfg.steps} (no "
            f"member improved by {cfg.min_improvement:.0%} in {cfg.patience} validations)",
            flush=True,
        )
    if run.best_state is not None:
        run.model.load_state_dict(run.best_state)
    seconds = time.perf_counter() - t0
    history.update(
        steps=run.step, seconds=seconds, tokens_per_s=run.tokens / max(seconds, 1e-9), kept=cfg.keep
    )
    return history
