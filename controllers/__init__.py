"""Planners (MPPI, CEM), the CasADi MPC baseline, the closed-loop runner and the refit loop.

Installed as ``tdm_mbrl.controllers``. casadi is imported only when
:class:`CasadiPendulumMPC` is first used.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from tdm_mbrl.controllers.cem import CEM
from tdm_mbrl.controllers.closed_loop import ClosedLoopResult, run_closed_loop
from tdm_mbrl.controllers.mppi import MPPI
from tdm_mbrl.controllers.optim import CEMSettings, MPPISettings
from tdm_mbrl.controllers.policy import PlanningPolicy, RandomPolicy
from tdm_mbrl.controllers.refit import plan_collect_refit, refit
from tdm_mbrl.envs.model_based import ModelBasedEnv

if TYPE_CHECKING:
    from tdm_mbrl.controllers.casadi_mpc import CasadiPendulumMPC

__all__ = [
    "CEM",
    "MPPI",
    "CasadiPendulumMPC",
    "ClosedLoopResult",
    "RandomPolicy",
    "make_planner",
    "plan_collect_refit",
    "refit",
    "run_closed_loop",
]


def __getattr__(name: str) -> Any:
    if name == "CasadiPendulumMPC":
        # Imported on first use: casadi is imported only where it is used.
        from tdm_mbrl.controllers.casadi_mpc import CasadiPendulumMPC

        return CasadiPendulumMPC
    raise AttributeError(f"module 'tdm_mbrl.controllers' has no attribute {name!r}")


def make_planner(
    kind: str | MPPISettings | CEMSettings, env: ModelBasedEnv, **settings: Any
) -> PlanningPolicy:
    """The planning policy ``kind`` on ``env``: ``"mppi"`` or ``"cem"``, or the planner a
    settings instance configures (``MPPISettings`` -> MPPI, ``CEMSettings`` -> CEM) with its
    values.

    ``settings`` are the planner's keyword arguments (see :class:`~tdm_mbrl.controllers.MPPI`
    and :class:`~tdm_mbrl.controllers.CEM`); with a settings instance they override its values.
    For scripts that pick a planner by name or nest its settings in their arguments.

    Example:
        >>> from tdm_mbrl.envs.model_based import ModelBasedEnv
        >>> from tdm_mbrl.envs.pendulum import PendulumDynamics
        >>> env = ModelBasedEnv(PendulumDynamics(), "Pendulum-v1")
        >>> type(make_planner("cem", env, horizon=10, num_samples=32, num_elites=4)).__name__
        'CEM'
        >>> make_planner(MPPISettings(horizon=10), env, num_samples=32).settings()["horizon"]
        10
    """
    planners: dict[str, type[PlanningPolicy]] = {"mppi": MPPI, "cem": CEM}
    if isinstance(kind, MPPISettings | CEMSettings):
        cls = MPPI if isinstance(kind, MPPISettings) else CEM
        return cls(env, kind, **settings)
    if kind not in planners:
        raise ValueError(f"unknown planner {kind!r}; use one of {sorted(planners)}")
    return planners[kind](env, **settings)
