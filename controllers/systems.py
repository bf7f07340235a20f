"""The systems of the paper's reproduction (``examples/reproduce_paper.py``): per system, its
data budget, the transformer and the baselines it trains, their training, and its closed loop
through the learned transformer against references on the same reset seeds.

A :class:`System` is settings only; :meth:`System.configs` gives every configuration one
training seed trains and plans with, :func:`build_model` each run's untrained model,
:func:`plan_and_score` one training seed's closed loop, :func:`reference_loops` the
references (exact dynamics where the task has them, random actions), and
:func:`open_loop_figures` and :func:`closed_loop_figures` the paper's figures and the loops'.
The result files these runs are kept in, their keys and the assembling across training seeds
are :mod:`tdm_mbrl.runs`'.
"""

from __future__ import annotations

import copy
import dataclasses
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tensordict import TensorDictBase

from tdm_mbrl import plots
from tdm_mbrl.baselines import MLPEnsemble, ProbabilisticEnsemble
from tdm_mbrl.controllers import make_planner
from tdm_mbrl.controllers.closed_loop import ClosedLoopResult, run_closed_loop
from tdm_mbrl.controllers.optim import CEMSettings, MPPISettings
from tdm_mbrl.controllers.policy import RandomPolicy
from tdm_mbrl.controllers.refit import plan_collect_refit
from tdm_mbrl.data import EpisodeStore
from tdm_mbrl.envs import ModelBasedEnv, get_task
from tdm_mbrl.envs.tasks import Task
from tdm_mbrl.evaluate import evaluate_models, median_trajectory
from tdm_mbrl.seeds import refit_round_seeds
from tdm_mbrl.train import TrainConfig
from tdm_mbrl.transformer_ensemble import TransformerEnsemble
from tdm_mbrl.world_model import TransformerWorldModel, WorldModelConfig

__all__ = [
    "RUN_CONFIG",
    "System",
    "build_model",
    "closed_loop_figures",
    "open_loop_figures",
    "plan_and_score",
    "planner_kind",
    "reference_loops",
    "traces",
    "tuned_pets",
]


def tuned_pets(setting: str = "cartpole", **overrides: Any) -> TrainConfig:
    """mbrl-lib's PETS training ``setting`` with early stopping (patience 4 validations, every
    250 steps, at most 10k steps: 2.56M transitions at the cartpole setting's batch of 256).
    The cartpole setting runs at the lr (constant) that ``benchmarks/pets_tuning.py`` chose on
    the system's held-out data (data and training seed 1000): 2.5e-4 on Pendulum, the default
    here; a system tuned to another lr passes it (Acrobot).

    Example:
        >>> tuned_pets().lr, tuned_pets(lr=2.25e-3).lr, tuned_pets("halfcheetah").batch_size
        (0.00025, 0.00225, 32)
    """
    base = {"steps": 10_000, "val_every": 250, "patience": 4, "progress": False}
    lr = {"lr": 2.5e-4} if setting == "cartpole" else {}
    return TrainConfig.mbrl_lib_pets(setting, **base | lr | overrides)


def _dims(env_id: str) -> dict[str, int]:
    task = get_task(env_id)
    return {"obs_dim": task.obs_dim, "action_dim": task.action_dim}


def planner_kind(settings: MPPISettings | CEMSettings) -> str:
    """``"cem"`` or ``"mppi"``: the planner ``settings`` configure."""
    return "cem" if isinstance(settings, CEMSettings) else "mppi"


def _fits(batch_size: int) -> dict[str, TrainConfig]:
    """Every system's training (4000 steps) and refit (1000 steps from lr 3e-4), validated
    every 250 steps; only the windows per step differ (about 1024 transitions / context)."""
    return {
        "train": TrainConfig(steps=4000, batch_size=batch_size, val_every=250),
        "refit": TrainConfig(
            steps=1000, batch_size=batch_size, val_every=250, warmup_steps=50, lr=3e-4
        ),
    }


@dataclass
class System:
    """One system's data budget, transformer, training and closed loop.

    Example:
        >>> s = System.acrobot()
        >>> s.num_trajectories, planner_kind(s.planner), s.tiny().num_trajectories
        (1000, 'cem', 12)
    """

    episode_steps: int
    """steps per random-action trajectory"""
    num_trajectories: int
    """random-action trajectories"""
    model: WorldModelConfig
    """the transformer (its dimensions are the env's)"""
    train: TrainConfig
    """the transformer's training (seed: each training seed; val_fraction: the validation split); the deterministic ensemble takes the same steps with train.batch_size * model.context_length transitions per step"""
    refit: TrainConfig
    """the refit rounds' fine-tuning of the first training seed's transformer (seed: that seed + 1)"""
    planner: MPPISettings | CEMSettings
    """the closed loop's planner (CEM over relaxed one-hot actions on Acrobot)"""
    real_context: int
    """real steps of history the planner conditions on"""
    seeds: str
    """closed-loop reset seeds"""
    height_weight: float = 0.0
    """Acrobot: tip-height shaping of the planning reward"""
    max_steps: int | None = None
    """closed-loop episode length (None: the env's limit)"""
    refit_rounds: int = 0
    """plan-collect-refit rounds before the closed-loop evaluation"""
    refit_episodes: int = 1
    """planner episodes per refit round"""
    loss_comparison: bool = False
    """also train with smooth L1 (the paper's Fig. 5)"""
    transformer_ensemble: int = 0
    """members of the transformer ensemble (0: none); each member trains with train, its full steps, on its own bootstrap resample; it trains on --transformer-ensemble-seeds"""
    pets: TrainConfig = field(default_factory=lambda: tuned_pets())
    """PETS's training (seed: each training seed), stopped early on validation"""

    @classmethod
    def pendulum(cls) -> System:
        """Pendulum-v1: MPPI, exact dynamics to compare with, and Fig. 5's smooth L1 run."""
        return cls(
            episode_steps=200, num_trajectories=2000,
            model=WorldModelConfig(**_dims("Pendulum-v1"), context_length=32),
            **_fits(batch_size=32),
            planner=MPPISettings(horizon=20, num_samples=200, temperature=0.2, noise_sigma=2.0),
            real_context=8, seeds="0-9", loss_comparison=True,
        )  # fmt: skip

    @classmethod
    def acrobot(cls) -> System:
        """Acrobot-v1: CEM over relaxed one-hot actions with tip-height shaping, and a
        transformer ensemble of 5."""
        return cls(
            episode_steps=500, num_trajectories=1000,
            model=WorldModelConfig(**_dims("Acrobot-v1"), context_length=32),
            **_fits(batch_size=32),
            planner=CEMSettings(horizon=25, num_samples=100, iterations=2, num_elites=10),
            real_context=1, seeds="0-9", height_weight=1.0, transformer_ensemble=5,
            # pets_tuning's choice on Acrobot's held-out data (pets_tuning/acrobot.json):
            # mbrl-lib's cartpole lr times 3; Pendulum's 2.5e-4 scored 13x its one-step error.
            pets=tuned_pets(lr=2.25e-3),
        )  # fmt: skip

    @classmethod
    def halfcheetah(cls) -> System:
        """HalfCheetah-v5: MPPI after 6 plan-collect-refit rounds."""
        return cls(
            episode_steps=200, num_trajectories=1000,
            model=WorldModelConfig(**_dims("HalfCheetah-v5"), context_length=16),
            **_fits(batch_size=64),
            planner=MPPISettings(horizon=10, num_samples=200, temperature=0.3, noise_sigma=0.3),
            real_context=1, seeds="0-2", max_steps=1000, refit_rounds=6,
            # mbrl-lib's own HalfCheetah setting (not tuned here). Its batch is 32 transitions,
            # so 10k steps are under 2 passes over the 190k training transitions, and the
            # validation loss still fell at the cap: 30k steps (about 5 passes), every 500.
            pets=tuned_pets("halfcheetah", steps=30_000, val_every=500),
        )  # fmt: skip

    def tiny(self) -> System:
        """The smoke run's copy: a few trajectories of at most 100 steps (the paper's protocol
        rolls each whole test trajectory out, re-encoding every step once the window slides),
        a few training and closed-loop steps, and a transformer ensemble of 2 members (so that
        the smoke run covers it)."""
        planner = dataclasses.replace(
            self.planner, horizon=min(self.planner.horizon, 5), num_samples=16, iterations=1,
            **({"num_elites": 4} if isinstance(self.planner, CEMSettings) else {}),
        )  # fmt: skip
        return dataclasses.replace(
            self, num_trajectories=12, episode_steps=min(self.episode_steps, 100),
            train=dataclasses.replace(self.train, steps=10, val_every=10),
            refit=dataclasses.replace(self.refit, steps=5, warmup_steps=5, val_every=10),
            planner=planner, seeds="0", max_steps=15, refit_rounds=min(self.refit_rounds, 1),
            transformer_ensemble=2,
            pets=dataclasses.replace(self.pets, steps=10, val_every=5, patience=1),
        )  # fmt: skip

    def paper_scale(self) -> System:
        """The paper's 100k trajectories and a longer schedule (for a GPU machine)."""
        train = dataclasses.replace(self.train, steps=50_000)
        return dataclasses.replace(self, num_trajectories=100_000, train=train)

    def configs(
        self, train_seed: int, ensemble: dict[str, int], pets_ensemble: dict[str, int]
    ) -> dict[str, Any]:
        """Every configuration the system trains and plans with, for one training seed:
        ``ensemble`` and ``pets_ensemble`` are the MLP ensembles' ``members``, ``hidden`` and
        ``layers``."""
        train = dataclasses.replace(self.train, seed=train_seed)
        # Same steps and transitions per step: a Markov model sees each window step as one
        # sample, with the one-step loss only.
        flat_batch = train.batch_size * self.model.context_length
        return {
            "model": self.model,
            "train": train,
            "smooth_l1": dataclasses.replace(train, loss="smooth_l1"),
            "pets": dataclasses.replace(self.pets, seed=train_seed),
            "mlp": dataclasses.replace(train, batch_size=flat_batch, kstep=0),
            "fine": dataclasses.replace(self.refit, seed=train_seed + 1),
            "planner": self.planner,
            "planner_kind": planner_kind(self.planner),
            "refit_seeds": refit_round_seeds(self.refit_rounds, self.refit_episodes),
            "ens": dict(ensemble),
            "pets_ens": dict(pets_ensemble),
        }

    def run_names(
        self, first: bool, ensembles: bool, transformer_ensemble: bool, deterministic: bool
    ) -> list[str]:
        """The models a training seed trains: the transformer; on the ``first`` seed Fig. 5's
        smooth L1 run where the system compares losses; where ``ensembles``, PETS's, the
        ``deterministic`` one and the transformer ensemble (where ``transformer_ensemble``
        and the system has one)."""
        names = ["transformer"] + (
            ["transformer_smooth_l1"] if self.loss_comparison and first else []
        )
        if ensembles:
            names += ["pets_ensemble"] + (["mlp_ensemble"] if deterministic else [])
            if self.transformer_ensemble and transformer_ensemble:
                names.append("transformer_ensemble")
        return names

    def check(self, name: str) -> None:
        """Raise ``ValueError`` before anything trains where the settings (``--<name>.*``)
        cannot run: a transformer ensemble trains on one-step losses only."""
        if self.transformer_ensemble and self.train.kstep:
            raise ValueError(
                f"--{name}.transformer-ensemble {self.transformer_ensemble} trains on one-step "
                f"losses: it cannot take --{name}.train.kstep {self.train.kstep} (set one of "
                "them to 0)"
            )

    def closed_loop_settings(self) -> dict[str, Any]:
        """What the closed loop runs, flat: the planner by name and its settings, the real
        context, the reset seeds, the episode length, the shaping and the refit rounds."""
        settings = {"planner": planner_kind(self.planner), **dataclasses.asdict(self.planner)}
        keys = ("real_context", "seeds", "max_steps", "height_weight", "refit_rounds",
                "refit_episodes")  # fmt: skip
        return settings | {k: getattr(self, k) for k in keys}

    def plan_task(self, task: Task) -> Task:
        """The task the planner sees: on Acrobot a shaped reward; the real env scores the
        episode."""
        return (
            dataclasses.replace(task, height_weight=self.height_weight)
            if self.height_weight
            else task
        )


#: Each run's train config: its key in :meth:`System.configs` (every member of the
#: transformer ensemble on the transformer's own schedule).
RUN_CONFIG = {"transformer": "train", "transformer_smooth_l1": "smooth_l1",
              "pets_ensemble": "pets", "mlp_ensemble": "mlp", "transformer_ensemble": "train"}  # fmt: skip


def build_model(
    name: str,
    s: System,
    c: dict[str, Any],
    wm_cfg: WorldModelConfig,
    dims: dict[str, int],
    train_seed: int,
) -> tuple[Any, dict[str, Any]]:
    """The untrained model of run ``name`` (from the global RNG, which the caller seeds) and
    the ``train_or_load`` arguments that train it; ``c`` is :meth:`System.configs`'."""
    if name == "pets_ensemble":
        return ProbabilisticEnsemble(**c["pets_ens"], **dims), {
            "fit": ProbabilisticEnsemble.fit,
            "method": "pets_ensemble",
        }
    if name == "mlp_ensemble":
        return MLPEnsemble(**c["ens"], **dims), {
            "fit": MLPEnsemble.fit,
            "method": "bootstrap_ensemble",
        }
    if name == "transformer_ensemble":  # members from tdm_mbrl.seeds.member_seed(train_seed)
        return TransformerEnsemble(wm_cfg, members=s.transformer_ensemble, seed=train_seed), {
            "fit": TransformerEnsemble.fit,
            "method": "transformer_ensemble",
        }
    return TransformerWorldModel(wm_cfg), {}


def traces(result: ClosedLoopResult) -> list[list[float]]:
    """A closed loop's per-episode progress traces as a result file keeps them (4 decimals:
    they only redraw the episodes figure)."""
    return [np.round(t, 4).tolist() for t in result.progress()]


def plan_and_score(
    s: System,
    task: Task,
    model: Any,
    fine: TrainConfig,
    data: tuple[EpisodeStore, EpisodeStore, TensorDictBase],
    others: dict[str, Any],
    num_starts: int,
    seed: int = 0,
    device: str = "cpu",
    num_envs: int = 10,
    progress: bool = False,
) -> dict[str, Any]:
    """MPC through one training seed's transformer on the real env from the reset seeds
    ``s.seeds``, after ``s.refit_rounds`` plan-collect-refit rounds (which fine-tune ``model``
    in place with the train config ``fine``: pass a copy to keep it); then every model's
    open-loop error on the planner's own closed-loop episodes ("on_policy"), next to that on
    the random-action test set. ``data``: the training and validation stores and the test
    episodes. Returns the summary, with the episodes' progress traces (:func:`traces`)."""
    train_view, val_view, test_td = data
    env = ModelBasedEnv(model, s.plan_task(task), device=device, real_context=s.real_context)
    policy = make_planner(s.planner, env)
    rounds, seconds, t0 = [], {}, time.perf_counter()
    scored = {"transformer": model} | others
    if s.refit_rounds:
        # Kept as trained on random data, to score next to the refit model.
        scored = {"transformer (random data only)": copy.deepcopy(model).eval()} | others
        seeds = refit_round_seeds(s.refit_rounds, s.refit_episodes)
        # The planner's episodes join a writable copy of the training episodes, tagged.
        rounds = plan_collect_refit(
            model, train_view.to_memory(), policy, task.env_id, seeds, fine, share=0.5,
            val_data=val_view, max_steps=s.max_steps, progress=progress, num_envs=num_envs,
        )  # fmt: skip
    seconds["refit"], t0 = time.perf_counter() - t0, time.perf_counter()
    learned = run_closed_loop(
        task.env_id, policy, s.seeds, s.max_steps, progress=progress, num_envs=num_envs
    )
    seconds["learned_episodes"] = time.perf_counter() - t0
    if s.refit_rounds:
        scored["transformer (refit on planner data)"] = model.eval()
    # Open-loop error on the planner's own states, against that on random-action data.
    t0 = time.perf_counter()
    on_policy = EpisodeStore.in_memory(task.obs_dim, task.action_dim)
    on_policy.extend(learned.episodes)
    horizon = min(100, int(on_policy.lengths.max()))
    keys = ("mse_1", "mse_10", "mse_30", "valid_horizon")
    on_policy_scores = {}
    for name, episodes in (("planner_episodes", on_policy.episodes()), ("random_test", test_td)):
        res = evaluate_models(
            scored, episodes, num_starts=num_starts, valid_horizon_steps=horizon, seed=seed,
            progress=False,
        )  # fmt: skip
        on_policy_scores[name] = {m: {k: r[k] for k in keys} for m, r in res.items()}
    seconds["on_policy_evaluate"] = time.perf_counter() - t0
    return {
        "learned": learned.summary() | {"planner": policy.settings(), "progress": traces(learned)},
        "on_policy": on_policy_scores | {"valid_horizon_steps": horizon},
        "refit_rounds": rounds,
        "seconds": seconds,
    }


def open_loop_figures(
    task: Task, first: Mapping[str, Any], test_td: TensorDictBase, fig_dir: str | Path
) -> list[Path]:
    """The paper's figures from the first training seed's runs (``first``: ``names``, their
    loaded ``models``, ``histories`` and ``results``, as
    :func:`~tdm_mbrl.runs.train_and_score` gives them), on the test trajectory with the
    median transformer error."""
    env_id, results, fig_dir = task.env_id, first["results"], Path(fig_dir)
    learned = {k: first["models"][k] for k in first["names"]}
    pick, true, preds = median_trajectory(learned, test_td, results["transformer"]["per_traj"])
    sl1 = preds.pop("transformer_smooth_l1", None)
    title = f"{env_id}: open-loop prediction from x_0 vs truth (test trajectory {pick})"
    figures = plots.plot_open_loop_figures(
        true, preds, results, fig_dir, obs_names=task.obs_names, dt=task.dt,
        histories=first["histories"], raw_mse=False, smooth=20, trajectory_title=title,
    )  # fmt: skip
    if sl1 is not None:
        title = f"{env_id}: transformer trained with MSE vs smooth L1 (Fig. 5)"
        pair = {"MSE loss": preds["transformer"], "smooth L1 loss": sl1}
        path = fig_dir / "mse_vs_smooth_l1.png"
        figures.append(plots.plot_trajectory(true, pair, path, task.obs_names, task.dt, title))
    return figures


def closed_loop_figures(
    task: Task,
    loops: Sequence[Mapping[str, Any]],
    reference: Mapping[str, Any],
    fig_dir: str | Path,
) -> list[Path]:
    """The closed loops' figures: every episode's return per controller (each planning seed's
    :func:`plan_and_score`, the :func:`reference_loops`), the first planning seed's refit
    rounds, and every episode's progress from the traces on file (a loop written before they were kept has
    none: it is left out of that figure)."""
    env_id, fig_dir = task.env_id, Path(fig_dir)
    returns = {f"learned, seed {r['train_seed']}": r["learned"]["returns"] for r in loops}
    progress = {f"learned, seed {r['train_seed']}": r["learned"].get("progress") for r in loops}
    for name, label in (("exact", "exact MPC"), ("random", "random")):
        if reference.get(name) is not None:
            returns[label] = reference[name]["returns"]
            progress[label] = reference[name].get("progress")
    title = f"{env_id}: closed-loop return on the real env"
    figures = [plots.plot_returns(returns, fig_dir / "closed_loop_returns.png", title)]
    if loops and loops[0]["refit_rounds"]:
        per_round = {f"round {r['round']}": r["returns"] for r in loops[0]["refit_rounds"]}
        per_round["evaluation"] = loops[0]["learned"]["returns"]
        title = f"{env_id}: return before each refit, then of the evaluation episodes (seed {loops[0]['train_seed']})"
        figures.append(plots.plot_returns(per_round, fig_dir / "refit_rounds.png", title))
    progress = {name: p for name, p in progress.items() if p}
    if any(name.startswith("learned") for name in progress):
        path = fig_dir / "closed_loop_episodes.png"
        figures.append(plots.plot_progress(task, progress, path))
    return figures


def reference_loops(
    s: System,
    task: Task,
    seed: int = 0,
    device: str = "cpu",
    num_envs: int = 10,
    progress: bool = False,
) -> dict[str, Any]:
    """The references every planning seed is compared with, on the same reset seeds: the same
    planner through the task's exact dynamics where it has them (``"exact"``, else None), and
    random actions (``"random"``, seeded by ``seed``), each with its progress traces."""
    controllers: dict[str, Any] = {"random": RandomPolicy(task, seed=seed)}
    exact = task.exact_dynamics()
    if exact is not None:
        env = ModelBasedEnv(exact, s.plan_task(task), device=device)
        controllers = {"exact": make_planner(s.planner, env)} | controllers
    out: dict[str, Any] = {"exact": None}
    for name, controller in controllers.items():
        res = run_closed_loop(
            task.env_id, controller, s.seeds, s.max_steps, progress=progress and name != "random",
            num_envs=num_envs,
        )  # fmt: skip
        out[name] = res.summary() | {"progress": traces(res)}
    return out
