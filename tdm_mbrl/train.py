"""Training loop for world models: AdamW, warmup + cosine decay, validation, checkpoints."""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import torch
from tensordict import TensorDictBase
from tqdm.auto import tqdm

from tdm_mbrl.dynamics import DynamicsModel
from tdm_mbrl.loss import check_loss, world_model_loss
from tdm_mbrl.normalizer import Normalizer

_KEYS = ("observation", "action", ("next", "observation"))


@dataclass
class TrainConfig:
    steps: int = 3000  # optimizer steps
    batch_size: int = 64  # windows per step
    window: int | None = None  # steps per window; None: the model's context_length
    lr: float = 1e-3  # peak learning rate
    min_lr: float = 1e-5  # floor of the cosine decay
    warmup_steps: int = 100
    weight_decay: float = 1e-4
    betas: tuple[float, float] = (0.9, 0.95)
    grad_clip: float = 1.0  # max gradient norm; 0 disables clipping
    kstep: int = 0  # extra k-step open-loop loss over the end of each window; 0 disables
    kstep_weight: float = 1.0
    loss: str = "mse"  # "mse" or "smooth_l1" on the normalized next-state delta
    val_fraction: float = 0.05  # held-out trajectories when no val_dataset is given
    val_every: int = 250
    val_windows: int = 512  # fixed validation windows, drawn once
    checkpoint_dir: str | None = None  # best.pt and last.pt are written here
    resume: bool = False  # continue from checkpoint_dir/last.pt when it exists
    seed: int = 0
    device: str = "cpu"
    bf16: bool = False  # bfloat16 autocast for the forward pass
    fit_normalizer: bool = True  # fit the model's normalizer on the training split
    log_dir: str | None = None  # CSV logs (TorchRL CSVLogger) go here
    progress: bool = True

    @classmethod
    def paper(cls, **overrides: object) -> TrainConfig:
        """TransDynaMo's published setting: AdamW lr 0.1, weight decay 1e-4, 600 steps of 64."""
        base = cls(
            steps=600,
            batch_size=64,
            lr=0.1,
            min_lr=0.1,
            warmup_steps=0,
            weight_decay=1e-4,
            betas=(0.9, 0.999),
            grad_clip=0.0,
        )
        return replace(base, **overrides)


def lr_at(step: int, cfg: TrainConfig) -> float:
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    span = max(1, cfg.steps - cfg.warmup_steps)
    progress = min(1.0, (step - cfg.warmup_steps) / span)
    return cfg.min_lr + 0.5 * (cfg.lr - cfg.min_lr) * (1.0 + math.cos(math.pi * progress))


class WindowSampler:
    """Draws windows ``[B, L]`` from trajectories ``[N, T]``, uniformly over (trajectory, start)."""

    def __init__(self, data: TensorDictBase, length: int, device: torch.device) -> None:
        n, t = data.batch_size
        if t < length:
            raise ValueError(f"trajectories have {t} steps, shorter than the window of {length}")
        keys = list(_KEYS) + (["mask"] if "mask" in data.keys() else [])
        self.data = data.select(*keys).to(device)
        self.length, self.n, self.t = length, n, t
        self.offsets = torch.arange(length, device=device)

    def sample(self, batch_size: int, generator: torch.Generator) -> TensorDictBase:
        dev = self.offsets.device
        traj = torch.randint(self.n, (batch_size,), generator=generator).to(dev)
        start = torch.randint(self.t - self.length + 1, (batch_size,), generator=generator).to(dev)
        return self.data[traj[:, None], start[:, None] + self.offsets]  # (B, L)


def check_finite(data: TensorDictBase, name: str = "dataset") -> None:
    for key in _KEYS:
        if not torch.isfinite(data[key]).all():
            raise ValueError(f"{name} entry {key!r} contains NaN or inf")


def _split(
    data: TensorDictBase, fraction: float, seed: int
) -> tuple[TensorDictBase, TensorDictBase]:
    n = data.batch_size[0]
    n_val = max(1, int(round(n * fraction)))
    if n_val >= n:
        raise ValueError(f"need at least 2 trajectories to hold some out, got {n}")
    perm = torch.randperm(n, generator=torch.Generator().manual_seed(seed))
    return data[perm[n_val:]], data[perm[:n_val]]


def _save_model(model: DynamicsModel, path: Path, **extra: object) -> None:
    if hasattr(model, "save"):
        model.save(path, **extra)
    else:
        torch.save({"state_dict": model.state_dict(), "extra": extra}, path)


def train_world_model(
    model: DynamicsModel,
    dataset: TensorDictBase,
    cfg: TrainConfig | None = None,
    val_dataset: TensorDictBase | None = None,
) -> dict:
    """Train ``model`` on trajectories ``dataset`` ``[N, T]``; returns the loss history.

    ``model`` is any :class:`DynamicsModel` with ``predict_delta``, ``normalizer`` and
    ``configure_optimizers`` (the transformer, the MLP baseline). Training windows have the
    model's own ``context_length`` unless ``cfg.window`` says otherwise, so training and
    evaluation see the same context. A Markov model (``context_length == 1``) may take longer
    windows: it predicts each step on its own, so a window only batches transitions.
    """
    cfg = cfg or TrainConfig()
    device = torch.device(cfg.device)
    if dataset.batch_dims != 2:
        raise ValueError(
            f"dataset must be trajectories [N, T], got batch_size {dataset.batch_size}"
        )
    check_finite(dataset)
    check_loss(cfg.loss)
    for key, dim in (("observation", model.obs_dim), ("action", model.action_dim)):
        if dataset[key].shape[-1] != dim:
            raise ValueError(
                f"dataset {key!r} has dimension {dataset[key].shape[-1]}, the model expects {dim}"
            )
    if val_dataset is None:
        dataset, val_dataset = _split(dataset, cfg.val_fraction, cfg.seed)
    else:
        check_finite(val_dataset, "val_dataset")

    torch.manual_seed(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed)
    model.to(device)
    ckpt_dir = Path(cfg.checkpoint_dir) if cfg.checkpoint_dir else None
    last_path = ckpt_dir / "last.pt" if ckpt_dir else None
    resuming = bool(cfg.resume and last_path is not None and last_path.exists())
    if cfg.fit_normalizer and not resuming:
        model.normalizer.load_state_dict(Normalizer.fit(dataset).state_dict())
    length = cfg.window or model.context_length
    if length > model.context_length and model.context_length != 1:
        raise ValueError(
            f"window={length} is longer than the model's context_length={model.context_length}"
        )
    train_sampler = WindowSampler(dataset, length, device)
    val_windows = WindowSampler(val_dataset, length, device).sample(
        cfg.val_windows, torch.Generator().manual_seed(cfg.seed + 1)
    )
    optimizer = model.configure_optimizers(cfg.weight_decay, cfg.lr, cfg.betas, device.type)
    history: dict = {"train_loss": [], "val_loss": [], "best_val": math.inf, "best_step": -1}
    step = 0
    if resuming:
        state = torch.load(last_path, map_location=device, weights_only=True)
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        gen.set_state(state["generator"])
        step = int(state["step"])
        history = state["history"]
    logger = None
    if cfg.log_dir:
        from torchrl.record.loggers import CSVLogger

        logger = CSVLogger(exp_name="train", log_dir=cfg.log_dir)
        logger.log_hparams({k: str(v) for k, v in asdict(cfg).items()})
    if ckpt_dir:
        ckpt_dir.mkdir(parents=True, exist_ok=True)

    autocast = torch.autocast(device.type, dtype=torch.bfloat16, enabled=cfg.bf16)

    def evaluate() -> float:
        # Always MSE, so runs trained with different losses compare on one scale.
        model.eval()
        with torch.no_grad(), autocast:
            losses = [
                world_model_loss(model, w)["loss_world_model"].item()
                for w in val_windows.split(256)
            ]
        model.train()
        return float(sum(losses) / len(losses))

    t0 = time.perf_counter()
    tokens = 0
    model.train()
    bar = tqdm(
        total=cfg.steps, initial=step, disable=not cfg.progress, desc="train", dynamic_ncols=True
    )
    while step < cfg.steps:
        for group in optimizer.param_groups:
            group["lr"] = lr_at(step, cfg)
        batch = train_sampler.sample(cfg.batch_size, gen)
        with autocast:
            losses = world_model_loss(model, batch, cfg.kstep, cfg.loss)
            loss = losses["loss_world_model"]
            if cfg.kstep:
                loss = loss + cfg.kstep_weight * losses["loss_kstep"]
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if cfg.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
        optimizer.step()
        step += 1
        tokens += batch.numel()
        loss_value = loss.item()
        if not math.isfinite(loss_value):
            raise FloatingPointError(f"training loss became {loss_value} at step {step}; lower lr")
        history["train_loss"].append((step, loss_value))
        if logger is not None:
            logger.log_scalar("train_loss", loss_value, step)
        bar.update(1)
        if step % cfg.val_every == 0 or step == cfg.steps:
            val = evaluate()
            history["val_loss"].append((step, val))
            if logger is not None:
                logger.log_scalar("val_loss", val, step)
            bar.set_postfix(loss=f"{loss_value:.2e}", val=f"{val:.2e}")
            if val < history["best_val"]:
                history["best_val"], history["best_step"] = val, step
                if ckpt_dir:
                    _save_model(model, ckpt_dir / "best.pt", step=step, val_loss=val)
            if ckpt_dir:
                torch.save(
                    {
                        "model": model.state_dict(),
                        "optimizer": optimizer.state_dict(),
                        "generator": gen.get_state(),
                        "step": step,
                        "history": history,
                    },
                    last_path,
                )
    bar.close()
    seconds = time.perf_counter() - t0
    history.update(steps=step, seconds=seconds, tokens_per_s=tokens / max(seconds, 1e-9))
    return history
