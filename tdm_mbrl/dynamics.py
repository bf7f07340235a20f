"""The small protocol every dynamics model follows: learned, analytic, or a control baseline.

``ModelBasedEnv``, the planners and the open-loop evaluation only talk to this interface, so
learned and exact dynamics are compared through one code path. It also owns the one checkpoint
format of the project (:data:`CHECKPOINT_FORMAT`): every model that can describe its
constructor (:meth:`DynamicsModel.config_dict`) saves and loads the same way.
"""

from __future__ import annotations

import importlib
import inspect
import json
from pathlib import Path
from typing import Any, Self

import torch
from torch import Tensor, nn

from tdm_mbrl.records import atomic_write

#: The version of the checkpoint format, in every checkpoint and every cache key
#: (:mod:`tdm_mbrl.cache`). A file without it or with another version is refused
#: (:func:`load_checkpoint`) and a cache entry of another version is never found: the model
#: is trained again. Change it whenever what a checkpoint or a key holds changes.
CHECKPOINT_FORMAT = "tdm_mbrl.checkpoint/2"
_REQUIRED_KEYS = ("kind", "config", "state_dict")
# Every DynamicsModel subclass by class name, filled by __init_subclass__, so that
# DynamicsModel.load can rebuild any kind of model from its checkpoint.
_KINDS: dict[str, type[DynamicsModel]] = {}
_CORE_MODULES = (  # the library's own kinds
    "tdm_mbrl.world_model",
    "tdm_mbrl.baselines",
    "tdm_mbrl.transformer_ensemble",
)


def atomic_torch_save(obj: Any, path: str | Path) -> None:
    """``torch.save(obj)`` to ``path`` so that a reader sees the old file or the new one,
    never a partial one (:func:`~tdm_mbrl.records.atomic_write`)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, lambda f: torch.save(obj, f))


def load_checkpoint(path: str | Path, map_location: Any = None) -> dict:
    """Read a :data:`CHECKPOINT_FORMAT` file safely (``weights_only=True``, no pickled code).

    Returns the whole dict: ``format``, ``kind``, ``config``, ``state_dict``, ``extra`` and,
    for a training loop's resumable checkpoint, ``train_state``.
    Raises ``FileNotFoundError`` for a missing file and ``ValueError`` for a truncated or
    corrupt file, a foreign file, or another format.
    """
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"{path} is a folder, not a checkpoint file")
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}")
    with open(path, "rb") as f:
        head = f.read(64)
    # torch.save writes a zip archive (PK..), or a pickle (0x80) in its legacy format.
    if not head.startswith((b"PK\x03\x04", b"\x80")):
        raise ValueError(
            f"{path} is not a readable checkpoint: {_what_file(head)}, not a torch file; "
            "give the model.pt that `train` writes (or a file of DynamicsModel.save)"
        )
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as err:  # torch raises several types for truncated or foreign files
        raise ValueError(
            f"{path} is not a readable checkpoint (truncated, corrupt or not a torch file): "
            f"{_torch_reason(err)}"
        ) from None
    _check_format(path, ckpt)
    missing = [k for k in _REQUIRED_KEYS if k not in ckpt]
    if missing:
        raise ValueError(f"{path} is an incomplete {CHECKPOINT_FORMAT} checkpoint: no {missing}")
    # The types the loaders rely on, so that a damaged entry is named here and not met as a
    # TypeError deep inside load_state_dict.
    for key, kinds in (("kind", str), ("config", dict), ("state_dict", dict), ("extra", dict)):
        if (
            key in ckpt
            and not isinstance(ckpt[key], kinds)
            and not (key == "extra" and ckpt[key] is None)
        ):
            raise ValueError(
                f"{path} is a corrupt {CHECKPOINT_FORMAT} checkpoint: its {key!r} is a "
                f"{type(ckpt[key]).__name__}, expected a {kinds.__name__}"
            )
    return ckpt


def _check_format(path: Path, ckpt: Any) -> None:
    """Refuse, in one line that names the fix, a file that is not of :data:`CHECKPOINT_FORMAT`:
    a checkpoint of another version or of none (written by older code), or a foreign file."""
    found = ckpt.get("format") if isinstance(ckpt, dict) else None
    if found == CHECKPOINT_FORMAT:
        return
    family = CHECKPOINT_FORMAT.rsplit("/", 1)[0]
    if isinstance(found, str) and found.startswith(family + "/"):
        raise ValueError(
            f"{path} is a checkpoint of format {found!r}, and this code reads "
            f"{CHECKPOINT_FORMAT!r} only: retrain the model to write it anew"
        )
    if found is None and isinstance(ckpt, dict) and {"kind", "state_dict"} <= ckpt.keys():
        raise ValueError(
            f"{path} is a checkpoint without a format version (this code reads "
            f"{CHECKPOINT_FORMAT!r}): retrain the model to write it anew"
        )
    detail = f"its format is {found!r}" if found is not None else "it has no 'format' entry"
    raise ValueError(f"{path} is not a {CHECKPOINT_FORMAT} checkpoint: {detail}")


def _what_file(head: bytes) -> str:
    """What a file that is no torch file looks like, from its first bytes."""
    if not head:
        return "it is empty"
    try:
        text = head.decode("utf-8")
    except UnicodeDecodeError:
        return "its bytes are not a torch zip archive or pickle"
    kind = "a JSON file" if text.lstrip()[:1] in ("{", "[") else "a text file"
    return f"it is {kind} (it begins {' '.join(text.split())[:40]!r})"


def _torch_reason(err: Exception) -> str:
    """torch's reason for refusing a file, in one short line, without its advice to load
    with ``weights_only=False`` (which would run any code a foreign file holds)."""
    text = str(err)
    if "weights only load failed" in text.lower() or "weights_only" in text:
        return (
            "it holds pickled Python objects, which a checkpoint of this project never does "
            "(a safe load refuses them)"
        )
    first = next((line.strip() for line in text.splitlines() if line.strip()), "")
    return f"{type(err).__name__}: {first}"


def _state_dict_mismatch(model: nn.Module, state: dict) -> str:
    """What keeps ``state`` from loading into ``model``, in one line ("" if nothing)."""
    expected = model.state_dict()
    missing = [k for k in expected if k not in state]
    unexpected = [k for k in state if k not in expected]
    shapes = [
        f"{k} {tuple(getattr(state[k], 'shape', ()))} vs {tuple(v.shape)}"
        for k, v in expected.items()
        if k in state and tuple(getattr(state[k], "shape", ())) != tuple(v.shape)
    ]
    parts = []
    for what, names in (
        ("missing", missing),
        ("unexpected", unexpected),
        ("of another shape (saved vs built)", shapes),
    ):
        if names:
            more = f" and {len(names) - 3} more" if len(names) > 3 else ""
            parts.append(f"{len(names)} tensors {what}: {', '.join(names[:3])}{more}")
    return "; ".join(parts)


class DynamicsModel(nn.Module):
    """Base class for models of ``x_{t+1} = f(x_{<=t}, u_{<=t})``.

    Subclasses set ``obs_dim``, ``action_dim`` and ``context_length`` (the number of steps the
    model conditions on; 1 for a Markov model) and implement :meth:`predict_next`.
    :meth:`imagine` has a generic re-encoding implementation (:meth:`_imagine`); models with a
    faster path (the transformer's KV cache) override :meth:`_imagine` and must return the
    same values.

    Example:
        >>> import torch
        >>> class ZeroDelta(DynamicsModel):
        ...     def __init__(self):
        ...         super().__init__()
        ...         self.obs_dim, self.action_dim, self.context_length = 3, 1, 1
        ...     def predict_next(self, obs, action, mask=None):
        ...         return obs
        >>> ZeroDelta().imagine(torch.zeros(1, 1, 3), torch.zeros(1, 0, 1),
        ...                     torch.zeros(8, 5, 1)).shape
        torch.Size([8, 5, 3])
    """

    obs_dim: int
    action_dim: int
    context_length: int
    checkpoint_extra: dict  # set by load(): the provenance saved with the model

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        _KINDS[cls.__name__] = cls

    def predict_next(self, obs: Tensor, action: Tensor, mask: Tensor | None = None) -> Tensor:
        """Next observation for every step of a window.

        Args:
            obs: ``(B, T, O)`` observations x_0..x_{T-1} of the window.
            action: ``(B, T, A)`` actions u_0..u_{T-1}.
            mask: ``(B, T)`` bool, True for real steps. Padding is on the left (episode start).
        Returns:
            ``(B, T, O)``: entry t predicts x_{t+1} from steps ``<= t`` only (causal).
        """
        raise NotImplementedError

    @property
    def heads(self) -> Any:
        """The model's learned reward/termination heads
        (:class:`~tdm_mbrl.heads.TransitionHeads`, submodule ``transition_heads``), or None."""
        return self._modules.get("transition_heads")

    def _head(self, kind: str) -> Any:
        """The heads, checked to have a ``kind`` ("reward" or "termination") head."""
        heads = self.heads
        if heads is None or not getattr(heads, f"has_{kind}"):
            raise ValueError(
                f"{type(self).__name__} has no {kind} head; build it with {kind}=True "
                f"(WorldModelConfig) or use the task's {kind}"
            )
        return heads

    def predict_reward(self, obs: Tensor, action: Tensor, next_obs: Tensor) -> Tensor:
        """The learned reward of transitions ``(..., O), (..., A), (..., O)`` -> ``(...,)``."""
        return self._head("reward").reward(obs, action, next_obs, self.normalizer)

    def predict_terminated(self, obs: Tensor, action: Tensor, next_obs: Tensor) -> Tensor:
        """The learned termination of transitions, bool ``(...,)``."""
        return self._head("termination").terminated(obs, action, next_obs, self.normalizer)

    @property
    def device(self) -> torch.device:
        for t in self.parameters():
            return t.device
        for t in self.buffers():
            return t.device
        return torch.device("cpu")

    def num_params(self) -> int:
        """Number of parameters (buffers such as a normalizer's statistics not counted)."""
        return sum(p.numel() for p in self.parameters())

    def check_inputs(self, obs: Tensor, action: Tensor) -> None:
        """Raise a clear error on wrong trailing dimensions or non-finite inputs."""
        if obs.shape[-1] != self.obs_dim:
            raise ValueError(
                f"observation has last dimension {obs.shape[-1]}, the model expects {self.obs_dim}"
            )
        if action.shape[-1] != self.action_dim:
            raise ValueError(
                f"action has last dimension {action.shape[-1]}, the model expects {self.action_dim}"
            )

    def check_history(self, obs: Tensor, action: Tensor, actions: Tensor) -> None:
        """Raise a clear error when a history ``(B, T, O)``, ``(B, T-1, A)`` and candidates
        ``(N, H, A)`` (``B`` is 1 or ``N``) or ``(B, N, H, A)`` do not fit together."""
        self.check_inputs(obs, actions)
        if obs.dim() != 3 or actions.dim() not in (3, 4):
            raise ValueError(
                f"expected obs (B, T, O) and actions (N, H, A) or (B, N, H, A), got "
                f"{tuple(obs.shape)} and {tuple(actions.shape)}"
            )
        if action.dim() != 3 or action.shape[0] != obs.shape[0]:
            raise ValueError(
                f"history actions must be (B, T-1, A) with B={obs.shape[0]}, got "
                f"{tuple(action.shape)}"
            )
        if action.shape[-2] != obs.shape[-2] - 1:
            raise ValueError(
                f"history has {obs.shape[-2]} observations and {action.shape[-2]} actions; "
                "expected one action fewer than observations"
            )
        if actions.dim() == 4 and actions.shape[0] != obs.shape[0]:
            raise ValueError(
                f"candidates (B, N, H, A) = {tuple(actions.shape)} need one history per batch "
                f"element; got {obs.shape[0]} histories"
            )
        if actions.dim() == 3 and obs.shape[0] not in (1, actions.shape[0]):
            raise ValueError(
                f"history batch {obs.shape[0]} must be 1 or match the {actions.shape[0]} candidates"
            )

    def decayed_parameters(self) -> set[int]:
        """The ``id`` of every parameter weight decay applies to: the weight matrices, not
        the biases or norms (nanoGPT's split)."""
        return {id(p) for p in self.parameters() if p.dim() >= 2}

    def configure_optimizers(
        self,
        weight_decay: float,
        learning_rate: float,
        betas: tuple[float, float],
        device_type: str,
    ) -> torch.optim.AdamW:
        """AdamW with decay on :meth:`decayed_parameters` only."""
        params = [p for p in self.parameters() if p.requires_grad]
        decayed = self.decayed_parameters()
        groups = [
            {"params": [p for p in params if id(p) in decayed], "weight_decay": weight_decay},
            {"params": [p for p in params if id(p) not in decayed], "weight_decay": 0.0},
        ]
        fused = device_type == "cuda" and "fused" in inspect.signature(torch.optim.AdamW).parameters
        extra = {"fused": True} if fused else {}
        return torch.optim.AdamW(groups, lr=learning_rate, betas=betas, **extra)

    @torch.no_grad()
    def imagine(
        self,
        obs: Tensor,
        action: Tensor,
        actions: Tensor,
        mask: Tensor | None = None,
        *,
        reference: bool = False,
    ) -> Tensor:
        """Roll candidate action sequences ``H`` steps from real histories.

        Args:
            obs: ``(B, T, O)`` real observations up to now; ``obs[:, -1]`` is the current x_t.
            action: ``(B, T-1, A)`` the real actions taken between those observations.
            actions: the candidates u_t..u_{t+H-1}: ``(N, H, A)``, all from one shared
                history (``B == 1``) or one history each (``B == N``); or ``(B, N, H, A)``,
                ``N`` candidates for each of ``B`` histories (B envs planned at once).
            mask: ``(B, T)`` bool, True for real steps (left padding at episode start).
            reference: use the generic re-encoding rollout of this base class even where
                the model has a faster path (to check the fast path, or time it).
        Returns:
            the predicted observations x_{t+1}..x_{t+H}, ``(N, H, O)`` or ``(B, N, H, O)``
            like ``actions``.

        Subclasses implement the grouped form :meth:`_imagine`; this method (with
        :meth:`_rollout`) only settles the shapes, so every model takes the same inputs.
        """
        self.check_history(obs, action, actions)
        if mask is None:
            mask = torch.ones(obs.shape[:2], dtype=torch.bool, device=obs.device)
        return self._rollout(obs, action, actions, mask, reference)

    def _rollout(
        self, obs: Tensor, action: Tensor, actions: Tensor, mask: Tensor, reference: bool
    ) -> Tensor:
        """:meth:`imagine` on checked inputs with a mask: candidates of either layout as the
        grouped ``(B, N, H, A)`` form of :meth:`_imagine` (or of this class's reference)."""
        b = obs.shape[0]
        rollout = (lambda *x: DynamicsModel._imagine(self, *x)) if reference else self._imagine
        if actions.dim() == 4:
            return rollout(obs, action, actions, mask)  # (B, N, H, O)
        n, h, a = actions.shape
        grouped = actions.view(b, n // b, h, a)  # B == 1: one group of N; B == N: N of one
        return rollout(obs, action, grouped, mask).reshape(n, h, self.obs_dim)

    def _imagine(self, obs: Tensor, action: Tensor, actions: Tensor, mask: Tensor) -> Tensor:
        """The rollout of :meth:`imagine` for ``(B, N, H, A)`` candidates: ``(B, N, H, O)``.

        This reference implementation re-encodes the last ``context_length`` steps at every
        imagined step, for every candidate; models with a faster path (the transformer's KV
        cache) override it and must return the same values.
        """
        b, n, h, a = actions.shape
        flat = actions.reshape(b * n, h, a)  # (M, H, A), M = B * N
        rows = lambda x: x.repeat_interleave(n, dim=0)  # noqa: E731 - (B, ...) -> (M, ...)
        if self.context_length == 1:  # Markov: only the current observation matters
            x = rows(obs[:, -1:])  # (M, 1, O)
            steps = []
            for k in range(h):
                x = self.predict_next(x, flat[:, k : k + 1])
                steps.append(x)
            return torch.cat(steps, dim=1).view(b, n, h, self.obs_dim)
        obs_seq, act_seq, mask_seq = rows(obs), rows(action), rows(mask)
        length = self.context_length
        preds = []
        for k in range(h):
            act_full = torch.cat([act_seq, flat[:, k : k + 1]], dim=1)  # (M, T+k, A)
            nxt = self.predict_next(
                obs_seq[:, -length:], act_full[:, -length:], mask_seq[:, -length:]
            )[:, -1:]  # (M, 1, O)
            preds.append(nxt)
            obs_seq = torch.cat([obs_seq, nxt], dim=1)
            act_seq = act_full
            mask_seq = torch.cat([mask_seq, mask_seq.new_ones(b * n, 1)], dim=1)
        return torch.cat(preds, dim=1).view(b, n, h, self.obs_dim)

    # ------------------------------------------------------------------ checkpoints
    def config_dict(self) -> dict[str, Any]:
        """The constructor config as a JSON-able dict; :meth:`from_config_dict` inverts it.

        Models that can be saved implement it. Weights and buffers (the normalizer's
        statistics included) are not config: they travel in the ``state_dict``.
        """
        raise NotImplementedError(
            f"{type(self).__name__} cannot be saved: it does not implement config_dict()"
        )

    @classmethod
    def from_config_dict(cls, config: dict[str, Any]) -> Self:
        """A freshly initialised model built from :meth:`config_dict`'s output."""
        return cls(**config)

    def save(
        self, path: str | Path, train_state: dict[str, Any] | None = None, **extra: Any
    ) -> None:
        """Write the model to one :data:`CHECKPOINT_FORMAT` file, atomically.

        Args:
            path: the file; its folder is created. The file is written to a temporary file
                in the same folder and renamed, so a killed job never leaves half a file.
            train_state: resumable training state (optimizer and generator state, step,
                history), stored under ``"train_state"``; :meth:`load` ignores it and
                :func:`load_checkpoint` returns it. Tensors, numbers, strings and
                lists/tuples/dicts of them only.
            extra: JSON-able provenance (data path, seeds, step, ...), given back as
                ``checkpoint_extra`` by :meth:`load`.
        """
        try:
            json.dumps(extra)
        except TypeError as err:
            raise TypeError(f"checkpoint extra must be JSON-able: {err}") from err
        ckpt: dict[str, Any] = {
            "format": CHECKPOINT_FORMAT,
            "kind": type(self).__name__,
            "config": self.config_dict(),
            "state_dict": {k: v.detach().cpu() for k, v in self.state_dict().items()},
            "extra": dict(extra),
        }
        if train_state is not None:
            ckpt["train_state"] = train_state
        atomic_torch_save(ckpt, path)

    @classmethod
    def load(cls, path: str | Path, map_location: Any = None) -> Self:
        """Rebuild a model saved by :meth:`save`; never unpickles code.

        ``DynamicsModel.load`` returns whatever kind the file holds; ``SomeModel.load``
        insists on ``SomeModel`` or a subclass of it. The saved provenance is set as
        ``model.checkpoint_extra``. With a device (or device string) as ``map_location`` the
        model is moved there.
        """
        ckpt = load_checkpoint(path, map_location)
        kind = ckpt["kind"]
        if kind not in _KINDS:  # a fresh process may not have imported the model's module
            for module in _CORE_MODULES:
                importlib.import_module(module)
        target = _KINDS.get(kind)
        if target is None:
            raise ValueError(
                f"{path} is a checkpoint of kind {kind}, which is not a known DynamicsModel "
                f"(known: {', '.join(sorted(_KINDS))}); import the module that defines it"
            )
        if not issubclass(target, cls):
            raise ValueError(
                f"{path} is a checkpoint of kind {kind}, not {cls.__name__}; "
                f"load it with {kind}.load or DynamicsModel.load"
            )
        try:
            model = target.from_config_dict(ckpt["config"])
        except TypeError as err:  # a key the constructor does not take
            raise ValueError(f"{path}: its config does not fit {kind}: {err}") from err
        mismatch = _state_dict_mismatch(model, ckpt["state_dict"])
        if mismatch:
            raise ValueError(f"checkpoint {path} does not match its config: {mismatch}")
        try:
            model.load_state_dict(ckpt["state_dict"])
        except (RuntimeError, TypeError, ValueError) as err:
            # torch lists every tensor on its own line; one line is enough to name it.
            detail = " ".join(line.strip() for line in str(err).splitlines()[:2])
            raise ValueError(f"checkpoint {path} does not match its config: {detail}") from err
        model.checkpoint_extra = dict(ckpt.get("extra") or {})
        if isinstance(map_location, str | torch.device):
            model.to(map_location)
        return model
