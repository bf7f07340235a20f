"""Learning inside the world model: the pieces of an MBPO-style agent, in TorchRL terms.

MBPO (Janner et al., 2019) trains a model-free agent on short model rollouts branched from
real states. Here the agent is TorchRL's :class:`~torchrl.objectives.SACLoss` with an actor
and critics from :mod:`torchrl.modules` (:func:`make_sac`); the branches are imagined in a
batched :class:`~tdm_mbrl.envs.ModelBasedEnv` from replay states *with their real history*
(:func:`branch_rollouts`), so a transformer world model sees the context it was trained on.
:class:`EpisodeAssembler` turns a TorchRL collector's batches into whole episodes for the
:class:`~tdm_mbrl.data.EpisodeStore` the world model trains on. The rules the agent examples
share live here too: :func:`agent_model_config` (the world model an agent learns in),
:func:`evaluate_returns` (closed-loop returns from held-out starts), :meth:`SACAgent.save` /
:meth:`SACAgent.load` (the agent's file) and :meth:`SACAgent.planner` (MPPI or CEM with the
agent's critics as terminal value and its actor as policy prior). ``examples/mbpo.py`` and
``examples/plan_with_value.py`` put the pieces together in flat loops.
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np
import torch
import tyro
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.data import Bounded, LazyTensorStorage, ReplayBuffer
from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import SACLoss, SoftUpdate

from tdm_mbrl.controllers import make_planner
from tdm_mbrl.controllers.closed_loop import run_closed_loop, seed_list
from tdm_mbrl.controllers.optim import CEMSettings, MPPISettings
from tdm_mbrl.controllers.policy import ObjectiveSettings
from tdm_mbrl.controllers.value import REDUCTIONS, ActorPrior, SACValue
from tdm_mbrl.data import EpisodeStore
from tdm_mbrl.dynamics import atomic_torch_save
from tdm_mbrl.envs.model_based import ModelBasedEnv
from tdm_mbrl.envs.tasks import Task, get_task
from tdm_mbrl.train import TrainConfig
from tdm_mbrl.world_model import TransformerWorldModel, WorldModelConfig

if TYPE_CHECKING:
    from tdm_mbrl.controllers.policy import PlanningPolicy

__all__ = [
    "AGENT_FORMAT",
    "ANCHORS_FILE",
    "Branches",
    "TRANSITION_KEYS",
    "AgentLoopSettings",
    "EpisodeAssembler",
    "SACAgent",
    "SACSettings",
    "agent_env",
    "agent_model_config",
    "branch_rollouts",
    "evaluate_returns",
    "load_seed_run",
    "make_sac",
    "published_anchors",
]

#: The format tag of :meth:`SACAgent.save`'s file.
AGENT_FORMAT = "tdm_mbrl.sac_agent/1"

#: The keys of a transition an off-policy agent trains on.
TRANSITION_KEYS = (
    "observation",
    "action",
    ("next", "observation"),
    ("next", "reward"),
    ("next", "terminated"),
    ("next", "done"),
)

#: Published returns to read learning curves against (see :func:`published_anchors`).
ANCHORS_FILE = Path(__file__).with_name("anchors.json")


def published_anchors(env_id: str, episode_steps: int | None = None) -> list[dict[str, Any]]:
    """The published returns on ``env_id`` (:data:`ANCHORS_FILE`): each with its ``label``,
    ``return``, the real env ``steps`` it took, the ``episode_steps`` of the episodes it is
    the return of and the ``env`` version it was measured on. With ``episode_steps``, only
    the anchors of episodes that long: a return over 20-step episodes is not comparable with
    one over 200-step episodes.

    Example:
        >>> [a["return"] for a in published_anchors("Pendulum-v1", episode_steps=200)]
        [-151.0, -157.0]
        >>> published_anchors("Pendulum-v1", episode_steps=20), published_anchors("Hopper-v5")
        ([], [])
    """
    data = json.loads(ANCHORS_FILE.read_text())
    env_id = data["same_as"].get(env_id, env_id)
    return [
        a
        for a in data["anchors"].get(env_id, [])
        if episode_steps is None or a["episode_steps"] == episode_steps
    ]


def _check_continuous(task: Task) -> None:
    if task.discrete or getattr(task, "discrete_obs", False):
        raise ValueError(
            f"{task.env_id}: the SAC agent needs a Box action and a Box observation space"
        )


def make_sac(
    task: Task | str,
    hidden: int = 256,
    depth: int = 2,
    gamma: float = 0.99,
    alpha_init: float = 1.0,
    device: torch.device | str | None = None,
) -> tuple[ProbabilisticActor, ValueOperator, SACLoss]:
    """A TorchRL SAC agent for ``task``: a tanh-Gaussian actor, two Q critics and the loss.

    The actor reads ``"observation"`` and writes ``"action"`` inside the task's bounds; the
    critics read ``"observation"`` and ``"action"`` and write ``"state_action_value"``. The
    loss is :class:`~torchrl.objectives.SACLoss` (two Q networks, a learned temperature, the
    target critics updated with :class:`~torchrl.objectives.SoftUpdate` by the caller), with a
    TD(0) value estimator of discount ``gamma``.

    Example:
        >>> actor, qvalue, loss = make_sac("Pendulum-v1", hidden=32)
        >>> td = TensorDict({"observation": torch.randn(4, 3)}, [4])
        >>> actor(td)["action"].shape, sorted(k for k in loss.out_keys if k.startswith("loss"))
        (torch.Size([4, 1]), ['loss_actor', 'loss_alpha', 'loss_qvalue'])
    """
    task = get_task(task) if isinstance(task, str) else task
    _check_continuous(task)
    o, a = task.obs_dim, task.action_dim
    low, high = task.action_low.to(device), task.action_high.to(device)
    spec = Bounded(low, high, (a,), device=device)
    net = nn.Sequential(
        MLP(o, 2 * a, depth=depth, num_cells=hidden, activation_class=nn.ReLU, device=device),
        NormalParamExtractor(),  # (..., 2A) -> loc, positive scale
    )
    actor = ProbabilisticActor(
        TensorDictModule(net, in_keys=["observation"], out_keys=["loc", "scale"]),
        in_keys=["loc", "scale"],
        spec=spec,
        distribution_class=TanhNormal,
        distribution_kwargs={"low": low, "high": high},
        return_log_prob=False,
    )
    qnet = MLP(o + a, 1, depth=depth, num_cells=hidden, activation_class=nn.ReLU, device=device)
    qvalue = ValueOperator(qnet, in_keys=["observation", "action"])
    loss = SACLoss(
        actor,
        qvalue,
        num_qvalue_nets=2,
        loss_function="l2",
        alpha_init=alpha_init,
        action_spec=spec,
    )
    loss.make_value_estimator(gamma=gamma)
    return actor, qvalue, loss


@dataclass
class SACSettings:
    """The agent: TorchRL's SAC trained on model transitions mixed with a few real ones
    (MBPO's mix); the examples nest it as ``--sac.*``."""

    hidden: int = 128  # actor and critic width
    lr: float = 1e-3  # learning rate of the actor, the critics and the temperature
    gamma: float = 0.99  # discount of the critics' TD target
    tau: float = 0.005  # target critic update rate
    batch_size: int = 256  # transitions per update
    real_ratio: float = 0.05  # share of real transitions in each batch
    utd: int = 5  # updates per real step

    def __post_init__(self) -> None:
        if not 0.0 <= self.real_ratio <= 1.0:
            raise ValueError(f"real_ratio must be in [0, 1], got {self.real_ratio}")
        if self.utd < 0 or self.batch_size < 1:
            raise ValueError(f"utd must be >= 0 and batch_size >= 1, got {self}")


class LoopParts(NamedTuple):
    """What an agent loop builds for a training seed (:meth:`AgentLoopSettings.parts`)."""

    agent: SACAgent
    model: TransformerWorldModel
    first_fit: TrainConfig
    refit: TrainConfig
    store: EpisodeStore
    real_rb: ReplayBuffer
    model_rb: ReplayBuffer
    generator: torch.Generator

    def state(self) -> dict[str, Any]:
        """Everything of these the loop changes as it goes, by the names a
        :class:`~tdm_mbrl.resume.LoopCheckpoint` saves them under."""
        return {
            "world_model": self.model,
            "sac_loss": self.agent.loss,
            "sac_optimizer": self.agent.optimizer,
            "real_buffer": self.real_rb,
            "model_buffer": self.model_rb,
            "store": self.store,
            "branch_generator": self.generator,
        }


@dataclass
class AgentLoopSettings:
    """What every agent loop of the project is set by (``examples/mbpo.py`` and
    ``examples/plan_with_value.py`` extend it with their own schedule, budgets and agent):
    the env, the seeds, the buffers, the world model and its fits. Fields are flags
    (``--model.n-layer``, ``--first-fit.steps``) of the scripts that extend it.

    Example:
        >>> AgentLoopSettings(env="HalfCheetah-v4").first_fit.fit_normalizer
        True
    """

    env: str = "Pendulum-v1"
    """a Gymnasium id with Box action and observation spaces (a SAC agent needs them)"""
    seeds: str = "0-2"
    """training seeds (tune on >= 1000)"""
    eval_seeds: str = "0-49"
    """reset seeds of the evaluation episodes (never used in training)"""
    real_steps: int = 5000
    """real env steps per seed, random ones included"""
    init_random_steps: int = 400
    """random-action steps before the agent or its planner acts"""
    eval_every: int = 1000
    """real steps between evaluations"""
    refit_every: int = 250
    """real steps between refits"""
    branches: int = 1000
    """imagined rollouts per round of updates (a collector batch, or a real episode)"""
    checkpoint_every: int = 0
    """real steps between checkpoints of the whole loop (<out-dir>/state/seed<k>/loop.pt),
    besides the one after every evaluation; 0: after evaluations only. A checkpoint waits
    for the end of the episode under way"""
    rollout_horizon: int = 5
    """steps per imagined rollout"""
    model_buffer: int = 100_000
    """imagined transitions kept"""
    real_buffer: int = 100_000
    """real transitions kept (a seed can be continued to this many real steps and keep all)"""
    threads: int = 2
    """torch.set_num_threads"""
    quick: tyro.conf.Suppress[bool] = False
    """a smoke run (set by --preset quick)"""
    model: WorldModelConfig = field(
        # Dimensions from --env (no flags); reward=True learns the reward even where the task
        # knows it, and a task without a known reward always gets both heads.
        default_factory=lambda: WorldModelConfig(
            obs_dim=3, action_dim=1, context_length=16, n_layer=2, n_embd=64
        )
    )
    """the transformer world model (its dimensions come from --env)"""
    first_fit: TrainConfig = field(
        default_factory=lambda: TrainConfig(**TrainConfig.schedule(1000), progress=False)
    )
    """the world model's first fit (seed: the training seed)"""
    refit: TrainConfig = field(
        default_factory=lambda: TrainConfig(
            **TrainConfig.schedule(200), progress=False, fit_normalizer=False
        )
    )
    """each later refit, which keeps the normalizer (seed: the training seed)"""
    sac: SACSettings = field(default_factory=SACSettings)
    """the agent"""

    def parts(self, task: Task, seed: int) -> LoopParts:
        """A training seed's fresh agent, world model, fits, store, buffers and branch
        generator, seeded by ``seed`` (the agent's weights drawn first, then the model's)."""
        torch.manual_seed(seed)
        gen = torch.Generator().manual_seed(seed)
        agent = SACAgent(task, self.sac)
        model = TransformerWorldModel(agent_model_config(self.model, task))
        return LoopParts(
            agent=agent,
            model=model,
            first_fit=dataclasses.replace(self.first_fit, seed=seed),
            refit=dataclasses.replace(self.refit, seed=seed),
            store=EpisodeStore.in_memory(task.obs_dim, task.action_dim, {"env_id": task.env_id}),
            real_rb=ReplayBuffer(storage=LazyTensorStorage(self.real_buffer)),
            model_rb=ReplayBuffer(storage=LazyTensorStorage(self.model_buffer)),
            generator=gen,
        )

    def smoke(self, fit_steps: int, refit_steps: int, **changes: Any) -> Any:
        """This loop's settings at a smoke run's sizes, the scripts' ``--preset quick``: two
        seeds, a 1-layer 32-wide model of context 8, fits of ``fit_steps`` and
        ``refit_steps`` steps, a 32-wide agent of batch 32 at one update per step; with
        ``changes`` (the script's budgets) on top.

        Example:
            >>> quick = AgentLoopSettings().smoke(20, 5, real_steps=300)
            >>> quick.model.n_layer, quick.first_fit.steps, quick.sac.utd, quick.real_steps
            (1, 20, 1, 300)
        """
        return dataclasses.replace(
            self,
            seeds="0-1",
            quick=True,
            model=dataclasses.replace(self.model, context_length=8, n_layer=1, n_embd=32),
            first_fit=dataclasses.replace(self.first_fit, **TrainConfig.schedule(fit_steps)),
            refit=dataclasses.replace(self.refit, **TrainConfig.schedule(refit_steps)),
            sac=dataclasses.replace(self.sac, hidden=32, batch_size=32, utd=1),
            **changes,
        )


class SACAgent:
    """The SAC agent of :class:`SACSettings`: :func:`make_sac`'s actor and loss, one Adam
    over the loss's parameters and the soft target update; :meth:`update` runs the MBPO
    updates.

    Example:
        >>> from torchrl.data import LazyTensorStorage
        >>> agent = SACAgent("Pendulum-v1", SACSettings(hidden=16, batch_size=8, utd=1))
        >>> rb = ReplayBuffer(storage=LazyTensorStorage(32))
        >>> _ = rb.extend(TensorDict({
        ...     "observation": torch.randn(32, 3), "action": torch.rand(32, 1) * 4 - 2,
        ...     "next": {"observation": torch.randn(32, 3), "reward": -torch.rand(32, 1),
        ...              "terminated": torch.zeros(32, 1, dtype=torch.bool),
        ...              "done": torch.zeros(32, 1, dtype=torch.bool)}}, [32]))
        >>> sorted(agent.update(rb, rb, steps=2))
        ['loss_actor', 'loss_alpha', 'loss_qvalue']
    """

    def __init__(
        self, task: Task | str, settings: SACSettings, device: torch.device | str | None = None
    ) -> None:
        self.settings = settings
        self.task = get_task(task) if isinstance(task, str) else task
        self.actor, self.qvalue, self.loss = make_sac(
            self.task, hidden=settings.hidden, gamma=settings.gamma, device=device
        )
        self.optimizer = torch.optim.Adam(self.loss.parameters(), lr=settings.lr)
        self.target = SoftUpdate(self.loss, tau=settings.tau)
        self.checkpoint_extra: dict[str, Any] = {}  # the ``extra`` of the file :meth:`load` read

    def update(self, real: ReplayBuffer, model: ReplayBuffer, steps: int) -> dict[str, float]:
        """``utd * steps`` updates, each on a batch of ``real_ratio`` real transitions and the
        rest from ``model``; returns the last update's losses."""
        s = self.settings
        n_real = max(1, round(s.batch_size * s.real_ratio))
        losses = None
        for _ in range(s.utd * steps):
            losses = self.loss(
                torch.cat([real.sample(n_real), model.sample(s.batch_size - n_real)])
            )
            total = losses["loss_actor"] + losses["loss_qvalue"] + losses["loss_alpha"]
            self.optimizer.zero_grad(set_to_none=True)
            total.backward()
            self.optimizer.step()
            self.target.step()
        if losses is None:
            return {}
        return {k: float(losses[k].detach()) for k in ("loss_actor", "loss_qvalue", "loss_alpha")}

    def state_dict(self) -> dict[str, Any]:
        """The agent's weights as plain tensors: the loss module's state (the actor's and the
        critics' parameters, the target critics and the temperature), on the CPU. The
        optimizer's state is not included: a loaded agent acts and plans, it does not resume
        training."""
        return {k: v.detach().cpu().clone() for k, v in self.loss.state_dict().items()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Load :meth:`state_dict`'s tensors into the loss module (strict); the actor, which
        shares its parameters with the loss, follows."""
        self.loss.load_state_dict(state)

    def save(self, path: str | Path, **extra: Any) -> None:
        """Write the agent to one file, atomically: :data:`AGENT_FORMAT`, the
        :class:`SACSettings`, the task's id, :meth:`state_dict` and ``extra`` (plain values),
        all readable with ``torch.load(..., weights_only=True)``.

        The file is written to a temporary file in the same folder (named by the pid, so a
        later save removes what a killed job left) and renamed over ``path``.
        """
        blob = {
            "format": AGENT_FORMAT,
            "settings": dataclasses.asdict(self.settings),
            "env_id": self.task.env_id,
            "state_dict": self.state_dict(),
            "extra": dict(extra),
        }
        atomic_torch_save(blob, path)

    @classmethod
    def load(
        cls,
        path: str | Path,
        task: Task | str | None = None,
        settings: SACSettings | None = None,
        device: torch.device | str | None = None,
    ) -> SACAgent:
        """The agent :meth:`save` wrote to ``path``, rebuilt from ``settings`` (default: the
        file's) for ``task`` (default: the file's env id) and loaded with its weights.

        Raises ``ValueError`` for a file of another format, another env, or settings whose
        networks do not match the file's weights.

        Example:
            >>> import tempfile
            >>> agent = SACAgent("Pendulum-v1", SACSettings(hidden=16))
            >>> path = Path(tempfile.mkdtemp()) / "agent.pt"
            >>> agent.save(path)
            >>> again = SACAgent.load(path)
            >>> obs = torch.zeros(2, 3)
            >>> torch.equal(SACValue(again.loss)(obs), SACValue(agent.loss)(obs))
            True
        """
        blob = torch.load(path, map_location="cpu", weights_only=True)
        found = blob.get("format") if isinstance(blob, dict) else None
        if found != AGENT_FORMAT:
            if isinstance(found, str) and found.startswith(AGENT_FORMAT.rsplit("/", 1)[0] + "/"):
                raise ValueError(
                    f"{path} is a SACAgent file of format {found!r}, and this code reads "
                    f"{AGENT_FORMAT!r} only: train the agent again to write it anew"
                )
            raise ValueError(f"{path} is not a SACAgent file ({AGENT_FORMAT})")
        task = blob["env_id"] if task is None else task
        task = get_task(task) if isinstance(task, str) else task
        if task.env_id != blob["env_id"]:
            raise ValueError(f"{path} holds an agent for {blob['env_id']}, not {task.env_id}")
        settings = settings if settings is not None else SACSettings(**blob["settings"])
        agent = cls(task, settings, device=device)
        state, own = blob["state_dict"], agent.loss.state_dict()
        bad = sorted(set(own) ^ set(state)) + sorted(
            k for k in set(own) & set(state) if own[k].shape != state[k].shape
        )
        if bad:
            raise ValueError(
                f"{path}: the weights do not fit these settings ({settings}): {len(bad)} "
                f"entries differ, e.g. {bad[0]}"
            )
        agent.load_state_dict(state)
        agent.checkpoint_extra = blob.get("extra", {})
        return agent

    def planner(
        self,
        settings: MPPISettings | CEMSettings,
        env: ModelBasedEnv,
        objective: ObjectiveSettings | None = None,
        value: str | None = "min",
        prior: bool = True,
    ) -> PlanningPolicy:
        """The planner of ``settings`` on ``env`` (MPPI or CEM, :func:`make_planner`)
        maximizing ``objective``'s discounted imagined return, ended by ``gamma^H V(x_H)``
        with ``V`` this agent's critics (:class:`SACValue` reduced by ``value``: ``"min"`` or
        ``"mean"``; ``None``: no terminal value), with the actor's sequences among the
        candidates (:class:`ActorPrior`) when ``prior``.

        The value and the prior read the agent's weights at every call: training the agent
        changes the plans.

        Example:
            >>> from tdm_mbrl.envs.pendulum import PendulumDynamics
            >>> agent = SACAgent("Pendulum-v1", SACSettings(hidden=16))
            >>> env = ModelBasedEnv(PendulumDynamics(), "Pendulum-v1")
            >>> plan = agent.planner(MPPISettings(horizon=3, num_samples=16), env,
            ...                      ObjectiveSettings(gamma=0.99, prior_samples=2))
            >>> s = plan.settings()
            >>> s["horizon"], s["value"], s["prior_samples"]
            (3, True, 2)
        """
        if value is not None and value not in REDUCTIONS:
            raise ValueError(f"value must be one of {', '.join(REDUCTIONS)} or None, got {value!r}")
        objective = objective if objective is not None else ObjectiveSettings()
        if objective.gamma is None:  # the critics' discount, so that V is in reward units
            objective = dataclasses.replace(objective, gamma=self.settings.gamma)
        return make_planner(
            settings,
            env,
            value=None if value is None else SACValue(self.loss, reduce=value),
            prior=ActorPrior(self.actor) if prior else None,
            **dataclasses.asdict(objective),
        )


def agent_model_config(model: WorldModelConfig, task: Task) -> WorldModelConfig:
    """The world model an agent learns in, from the script's ``model`` for ``task``: the
    task's dimensions, and a learned reward and termination head where the task has no known
    reward (``model.reward`` / ``model.termination`` switch them on anywhere else).

    Example:
        >>> cfg = WorldModelConfig(obs_dim=3, action_dim=1, n_layer=1, n_embd=32)
        >>> hopper = agent_model_config(cfg, get_task("Hopper-v5"))
        >>> hopper.obs_dim == get_task("Hopper-v5").obs_dim, hopper.reward, hopper.termination
        (True, True, True)
        >>> agent_model_config(cfg, get_task("Pendulum-v1")) == cfg
        True
    """
    unknown = not task.known_reward
    return dataclasses.replace(
        model,
        obs_dim=task.obs_dim,
        action_dim=task.action_dim,
        reward=model.reward or unknown,
        termination=model.termination or unknown,
    )


def agent_env(model: Any, task: Task | str, **kwargs: Any) -> ModelBasedEnv:
    """The model-based env an agent and its planner imagine in: the reward of ``model``'s
    reward head where it has one (:func:`agent_model_config` gives it one where the task has
    no known reward), else the task's; ``kwargs`` go to :class:`ModelBasedEnv`
    (``batch_size``, ``nonfinite``, ...).

    Example:
        >>> from tdm_mbrl import TransformerWorldModel
        >>> cfg = WorldModelConfig(obs_dim=3, action_dim=1, n_layer=1, n_embd=32, reward=True)
        >>> agent_env(TransformerWorldModel(cfg), "Pendulum-v1", batch_size=[4]).batch_size
        torch.Size([4])
    """
    heads = getattr(model, "heads", None)
    learned = heads is not None and heads.has_reward
    return ModelBasedEnv(model, task, reward="model" if learned else "task", **kwargs)


def evaluate_returns(
    task: Task | str, policy: Any, seeds: Iterable[int] | str, max_steps: int | None = None
) -> list[float]:
    """The return of one real episode per reset seed in ``seeds`` under ``policy`` (a
    TensorDict policy such as the actor, or a planner), all envs in lockstep
    (:func:`~tdm_mbrl.controllers.run_closed_loop` with ``num_envs=len(seeds)``), each at
    most ``max_steps`` steps (default: the env's time limit).

    Example:
        >>> agent = SACAgent("Pendulum-v1", SACSettings(hidden=16))
        >>> len(evaluate_returns("Pendulum-v1", agent.actor, [0, 1], max_steps=5))
        2
    """
    seeds = seed_list(seeds)
    res = run_closed_loop(
        task, policy, seeds, max_steps=max_steps, progress=False, num_envs=len(seeds)
    )
    return [float(r) for r in res.returns]


class EpisodeAssembler:
    """Whole episodes out of a TorchRL collector's batches, for an :class:`EpisodeStore`.

    A collector's batch of ``frames_per_batch`` steps ends wherever the budget does, often
    inside an episode. :meth:`add` keeps each unfinished episode's steps until its
    ``("next", "done")`` comes and returns the finished ones, flat, with an ``"episode"``
    id per episode (from TorchRL's ``("collector", "traj_ids")``), ready for
    :meth:`EpisodeStore.extend`.

    Example:
        >>> steps = lambda ids, done: TensorDict({
        ...     "observation": torch.zeros(len(ids), 3), "action": torch.zeros(len(ids), 1),
        ...     ("next", "observation"): torch.zeros(len(ids), 3),
        ...     ("next", "done"): torch.tensor(done)[:, None],
        ...     ("collector", "traj_ids"): torch.tensor(ids)}, [len(ids)])
        >>> asm = EpisodeAssembler()
        >>> asm.add(steps([0, 0, 0], [False, False, False])).batch_size  # none finished yet
        torch.Size([0])
        >>> asm.add(steps([0, 1], [True, False]))["episode"].tolist()
        [0, 0, 0, 0]
    """

    def __init__(self) -> None:
        self._pending: TensorDictBase | None = None

    def add(self, batch: TensorDictBase) -> TensorDictBase:
        """The episodes that ``batch`` finished, flat ``[S]`` (possibly empty)."""
        if batch.batch_dims != 1:
            batch = batch.reshape(-1)  # a collector over several envs: [E, T] -> steps
        steps = batch if self._pending is None else torch.cat([self._pending, batch])
        ids = steps.get(("collector", "traj_ids"))
        done = steps.get(("next", "done")).reshape(-1)
        finished = torch.unique(ids[done])
        keep = torch.isin(ids, finished)
        self._pending = steps[~keep] if bool((~keep).any()) else None
        out = steps[keep]
        # Episodes contiguous and in the order they finished, as the store wants them.
        order = torch.argsort(ids[keep], stable=True)
        out = out[order]
        out.set("episode", out.get(("collector", "traj_ids")).clone())
        return out

    @property
    def pending_steps(self) -> int:
        """Steps of unfinished episodes held back."""
        return 0 if self._pending is None else int(self._pending.batch_size[0])


class Branches(NamedTuple):
    """What :func:`branch_rollouts` imagined."""

    transitions: TensorDict
    """the kept steps, flat ``[S]``, in :data:`TRANSITION_KEYS`"""
    cut: int
    """branches a non-finite prediction ended (that step and the ones after it dropped)"""


@torch.no_grad()
def branch_rollouts(
    env: ModelBasedEnv,
    store: EpisodeStore,
    policy: Any,
    num: int,
    horizon: int,
    generator: torch.Generator,
) -> Branches:
    """``num`` imagined rollouts of ``horizon`` steps under ``policy``, branched from real
    states of ``store`` with their real history (the model's context window), as flat
    transitions in :data:`TRANSITION_KEYS`.

    ``env``'s batch must be ``[num]`` (or empty). Each branch starts at a uniformly drawn real
    step, with the steps before it in its episode as the model's context
    (:meth:`ModelBasedEnv.state_from_window`). The policy samples (exploration on). A branch
    keeps its steps up to and including its first predicted termination. A step the env
    truncated (``ModelBasedEnv(nonfinite="truncate")``: the model predicted something
    non-finite) is no transition at all: it and the rest of its branch are dropped, with
    neither a reward nor a terminal transition stored, and :attr:`Branches.cut` counts those
    branches.

    Example:
        >>> from tdm_mbrl.envs.pendulum import PendulumDynamics
        >>> from tdm_mbrl.envs.real import rollout
        >>> store = EpisodeStore.in_memory(3, 1)
        >>> _ = store.extend(rollout("Pendulum-v1", "random", "0-1", max_steps=20))
        >>> env = ModelBasedEnv(PendulumDynamics(), "Pendulum-v1", context_length=4,
        ...                     batch_size=[8])
        >>> actor, _, _ = make_sac("Pendulum-v1", hidden=16)
        >>> out = branch_rollouts(env, store, actor, 8, 5, torch.Generator().manual_seed(0))
        >>> out.transitions.shape, out.cut
        (torch.Size([40]), 0)
    """
    if horizon < 1 or num < 1:
        raise ValueError(f"num and horizon must be >= 1, got {num} and {horizon}")
    windows = store.sample_windows(
        num, env.context_length, generator, keys=("observation", "action")
    )
    td, steps = env.state_from_window(windows), []
    # env.step and step_mdp rather than env.rollout: a rollout that goes on past a done
    # resets that branch, drawing a start state from the real env only to drop it below.
    with set_exploration_type(ExplorationType.RANDOM):
        for _ in range(horizon):
            td = env.step(policy(td))
            steps.append(td.select(*TRANSITION_KEYS, ("next", "truncated")))
            td = step_mdp(td)
    td = torch.stack(steps, dim=1)  # [num, H]
    ended = td.get(("next", "terminated")).reshape(num, -1).to(torch.int64)
    cut = td.get(("next", "truncated")).reshape(num, -1)
    # Steps up to and including a branch's first termination are its episode; a truncated
    # step (a non-finite prediction) and everything after it are not.
    alive = (ended.cumsum(-1) - ended) == 0
    cuts = cut & alive
    alive &= cuts.to(torch.int64).cumsum(-1) == 0
    return Branches(td.exclude(("next", "truncated"))[alive], int(cuts.any(-1).sum()))


def transitions(batch: TensorDictBase) -> TensorDict:
    """A collector batch's steps ``[S]`` in :data:`TRANSITION_KEYS` (for a replay buffer)."""
    return batch.reshape(-1).select(*TRANSITION_KEYS).clone()


def action_timer(actor: Any, task: Task, calls: int = 200) -> float:
    """Median ms of one deterministic action for one observation (the agent's latency)."""
    obs = torch.zeros(1, task.obs_dim)
    times = []
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(calls):
            t0 = time.perf_counter()
            actor(TensorDict({"observation": obs}, [1]))
            times.append((time.perf_counter() - t0) * 1e3)
    return float(np.median(times))


def load_seed_run(run_dir: str | Path, seed: int) -> dict[str, Any]:
    """The record ``<run_dir>/results/seed<k>.json`` of one seed of an agent loop
    (``examples/plan_with_value.py``), with ``"paths"``: its saved ``world_model`` and
    ``agent`` resolved against ``run_dir``. A record without saved models, or one whose files
    are missing, is refused with a message that names the fix."""
    run_dir = Path(run_dir)
    path = run_dir / "results" / f"seed{seed}.json"
    if not path.is_file():
        raise FileNotFoundError(f"no {path}: run examples/plan_with_value.py --out-dir {run_dir}")
    run = json.loads(path.read_text())
    models = run.get("models")
    if not models:
        raise ValueError(f"{path} records no saved models: run that seed again")
    run["paths"] = {k: run_dir / v for k, v in models.items()}
    for p in run["paths"].values():
        if not p.is_file():
            raise FileNotFoundError(f"{path} names {p}, which is missing")
    return run
