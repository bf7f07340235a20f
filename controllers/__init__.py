"""Planners (MPPI, CEM), the CasADi MPC baseline, the closed-loop runner and the refit loop.

Installed as ``tdm_mbrl.controllers``. casadi is imported only when
:class:`CasadiPendulumMPC` is first used.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from tdm_mbrl.controllers.cem import CEM
from tdm_mbrl.controllers.closed_loop import ClosedLoopResult, run_closed_loop
from tdm_mbrl.controllers.mppi import MPPI
from tdm_mbrl.controllers.policy import RandomPolicy, make_planner
from tdm_mbrl.controllers.refit import plan_collect_refit, refit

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
        from tdm_mbrl.controllers.casadi_mpc import CasadiPendulumMPC

        return CasadiPendulumMPC
    raise AttributeError(f"module 'tdm_mbrl.controllers' has no attribute {name!r}")
