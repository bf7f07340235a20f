"""Planners (MPPI, CEM), the CasADi MPC baseline and the closed-loop runner.

Installed as ``tdm_mbrl.controllers``. casadi is imported only when
:class:`CasadiPendulumMPC` is first used.
"""

from __future__ import annotations

from typing import Any

from tdm_mbrl.controllers.cem import CEM
from tdm_mbrl.controllers.closed_loop import ClosedLoopResult, run_closed_loop, seed_list
from tdm_mbrl.controllers.mppi import MPPI
from tdm_mbrl.controllers.optim import CEMOptimizer, MPPIOptimizer
from tdm_mbrl.controllers.policy import PlanningPolicy, RandomPolicy

__all__ = [
    "CEM",
    "MPPI",
    "CEMOptimizer",
    "CasadiPendulumMPC",
    "ClosedLoopResult",
    "MPPIOptimizer",
    "PlanningPolicy",
    "RandomPolicy",
    "run_closed_loop",
    "seed_list",
]


def __getattr__(name: str) -> Any:
    if name == "CasadiPendulumMPC":
        from tdm_mbrl.controllers.casadi_mpc import CasadiPendulumMPC

        return CasadiPendulumMPC
    raise AttributeError(f"module 'tdm_mbrl.controllers' has no attribute {name!r}")
