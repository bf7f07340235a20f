"""Multiple-shooting NMPC for Pendulum-v1: CasADi + IPOPT on the exact discrete dynamics.

The model is :func:`tdm_mbrl.envs.pendulum.pendulum_step` evaluated on CasADi symbols, so the
controller plans with the very equations Gymnasium steps. The NLP is built once in ``__init__``
(one ``nlpsol``) and every control step only calls it with a new initial state and guess.
"""

from __future__ import annotations

import math
import time
from typing import Any, Literal

import casadi as ca
import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from tdm_mbrl.envs.pendulum import PendulumParams, angle_normalize, pendulum_step

AngleCost = Literal["cos", "poly", "wrapped"]
Restarts = Literal["never", "first", "stuck", "always"]

# Cubic in y = 1 - cos(th): the first two terms are the series of arccos(1 - y)^2 (so it equals
# th^2 up to O(th^6) near the top) and the cubic coefficient makes it hit pi^2 at the bottom.
_POLY_C3 = (math.pi**2 - 4.0 - 4.0 / 3.0) / 8.0
# Per-stage layout of the decision vector: [u_k, th_{k+1}, thdot_{k+1}, slack_{k+1}].
_NZ = 4


def _angle_cost(th: Any, kind: AngleCost) -> Any:
    """Smooth, 2*pi-periodic stand-in for Gymnasium's ``angle_normalize(th) ** 2``."""
    if kind == "cos":
        return 2.0 * (1.0 - ca.cos(th))  # th^2 near the top, but only 4 (not pi^2) at the bottom
    if kind == "poly":
        y = 1.0 - ca.cos(th)
        return 2.0 * y + y**2 / 3.0 + _POLY_C3 * y**3
    # The exact wrapped square: a concave kink at the bottom only, where no optimum sits.
    return ca.atan2(ca.sin(th), ca.cos(th)) ** 2


def _np_step(th: float, thdot: float, u: float, params: PendulumParams) -> tuple[float, float]:
    """The real (clipped) Pendulum-v1 step in numpy, for rollouts of initial guesses."""
    return pendulum_step(th, thdot, u, sin=math.sin, clip=np.clip, params=params)


class CasadiPendulumMPC(TensorDictModuleBase):
    """Nonlinear MPC for ``Pendulum-v1`` with multiple shooting and IPOPT.

    Decision variables are the torques ``u_0..u_{H-1}`` and the predicted states
    ``x_1..x_H`` (``x = [th, thdot]``), tied by the exact discrete Pendulum-v1 step as equality
    constraints. The stage cost is Gymnasium's cost with a smooth periodic angle term
    (``angle_cost``), plus a terminal cost ``terminal_weight * (angle + 0.1 thdot^2)`` that
    stands in for the cost-to-go beyond the horizon. Each step is warm-started from the shifted
    previous plan (primal and, with ``warm_start_duals``, dual). To avoid the local minimum in
    which the pendulum hangs at ``th ~ 2.7`` pushing with ``u = -2``, the solve is repeated from
    cold, dynamically feasible guesses (rollouts of ``u = +2``, ``u = -2`` and an
    energy-pumping law) according to ``restarts``; the lowest-cost converged plan wins.

    When no solve converges (an exception or a non-success IPOPT status), the controller plays
    the last good plan shifted by one step and counts the step in ``failures``; with no plan
    left it plays an energy-pumping torque. ``last_status`` is the IPOPT ``return_status`` of
    the step and ``stats`` holds one dict per step (status, success, fallback, solves,
    iterations, cost, solve_ms). After each step ``planned_actions`` ``(H,)`` and
    ``predicted_states`` ``(H + 1, 2)`` (rows ``[th, thdot]``, row 0 the measured state) hold
    the plan. ``solver`` is the CasADi ``nlpsol`` used for the warm-started solve; it may be
    replaced by another with the same NLP (e.g. built with other IPOPT options).

    Args:
        horizon: number of predicted steps ``H`` (``dt = 0.05``).
        terminal_weight: weight of the terminal cost on ``x_H``.
        angle_cost: ``"poly"`` (smooth, equal to the wrapped square at top and bottom),
            ``"cos"`` (``2 (1 - cos th)``) or ``"wrapped"`` (exact, kink at the bottom).
        restarts: when to also solve from the cold guesses: ``"never"`` (warm start only),
            ``"first"`` (first step of an episode), ``"stuck"`` (first step, and whenever the
            warm-started plan fails or does not end within ``stuck_angle`` of the top) or
            ``"always"``.
        stuck_angle: terminal angle (rad) beyond which a plan counts as stuck.
        warm_start_duals: also warm-start IPOPT's multipliers (``warm_start_init_point``).
        max_iter: IPOPT iteration limit; ``max_iter=0`` makes every solve fail (for tests).
        tol: IPOPT convergence tolerance.
        speed_penalty: L1 weight on the slack of the soft bound ``|thdot| <= 8``.
        params: the pendulum constants (default: Pendulum-v1's).
        device: device of the action tensor written by ``forward`` (default: the
            observation's device).

    Example:
        >>> import gymnasium as gym
        >>> mpc = CasadiPendulumMPC(horizon=30)
        >>> env = gym.make("Pendulum-v1")
        >>> obs, _ = env.reset(seed=0)
        >>> action = mpc.act(obs)
        >>> action.shape, bool(abs(action[0]) <= 2.0), mpc.last_status
        ((1,), True, 'Solve_Succeeded')
    """

    def __init__(
        self,
        horizon: int = 60,
        *,
        terminal_weight: float = 10.0,
        angle_cost: AngleCost = "poly",
        restarts: Restarts = "stuck",
        stuck_angle: float = 0.5,
        warm_start_duals: bool = True,
        max_iter: int = 200,
        tol: float = 1e-6,
        speed_penalty: float = 100.0,
        params: PendulumParams | None = None,
        device: torch.device | str | None = None,
    ) -> None:
        super().__init__()
        if horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {horizon}")
        if angle_cost not in ("cos", "poly", "wrapped"):
            raise ValueError(f"angle_cost must be 'cos', 'poly' or 'wrapped', got {angle_cost!r}")
        if restarts not in ("never", "first", "stuck", "always"):
            raise ValueError(
                f"restarts must be 'never', 'first', 'stuck' or 'always', got {restarts!r}"
            )
        if max_iter < 0:
            raise ValueError(f"max_iter must be >= 0, got {max_iter}")
        self.in_keys = ["observation"]
        self.out_keys = ["action"]
        self.horizon = horizon
        self.params = PendulumParams() if params is None else params
        self.device = None if device is None else torch.device(device)
        self.restarts = restarts
        self._cos_stuck = math.cos(stuck_angle)
        self._warm_duals = warm_start_duals
        self.solver, self._cold_solver = self._build(
            terminal_weight, angle_cost, max_iter, tol, speed_penalty
        )
        self.failures = 0
        self.last_status: str | None = None
        self.stats: list[dict[str, Any]] = []
        self.reset()

    def _build(
        self,
        terminal_weight: float,
        angle_cost: AngleCost,
        max_iter: int,
        tol: float,
        speed_penalty: float,
    ) -> tuple[ca.Function, ca.Function]:
        """Build the NLP once; returns (warm-start solver, cold-start solver)."""
        p, h = self.params, self.horizon
        z = ca.SX.sym("z", _NZ * h)
        x0 = ca.SX.sym("x0", 2)
        zk = ca.reshape(z, _NZ, h)  # column k: [u_k, th_{k+1}, thdot_{k+1}, slack_{k+1}]
        u, th_next, w_next, slack = zk[0, :], zk[1, :], zk[2, :], zk[3, :]
        th = ca.horzcat(x0[0], th_next[:-1])  # (1, H): th_0..th_{H-1}
        w = ca.horzcat(x0[1], w_next[:-1])

        # Pendulum-v1 clips u to +-2 and the new speed to +-8. Both clips become constraints
        # and the equations use an identity clip: u has box bounds +-2 and |thdot_{k+1}| <= 8
        # is a state bound, so on the feasible set neither clip is active and the identity
        # equations are exactly Gymnasium's step (no smoothing error anywhere), while the NLP
        # stays smooth. A plan may ride the bound (thdot = 8 exactly), where the clipped and
        # unclipped steps agree; it only loses the option of letting the clip brake the
        # pendulum, which a good swing-up does not need (from upright at rest the pendulum
        # reaches sqrt(60) ~ 7.75 rad/s at the bottom). On 100 real episodes the first
        # predicted state matched Gymnasium's to 3e-7 (benchmarks/casadi_mpc.py). The bound is
        # soft, an exact L1 penalty on a slack, so that a start that cannot avoid overspeed
        # (thdot = 8 while gravity accelerates) still gives a feasible NLP, not a failure.
        f_th, f_w = pendulum_step(th, w, u, sin=ca.sin, clip=lambda x, lo, hi: x, params=p)
        g = ca.vertcat(th_next - f_th, w_next - f_w, w_next - slack, w_next + slack)
        g = ca.reshape(g, -1, 1)  # per stage: 4 constraints, interleaved like z

        stage = _angle_cost(th, angle_cost) + 0.1 * w**2 + 0.001 * u**2
        terminal = _angle_cost(th_next[-1], angle_cost) + 0.1 * w_next[-1] ** 2
        cost = ca.sum2(stage) + terminal_weight * terminal + speed_penalty * ca.sum2(slack)

        inf = np.inf
        self._lbz = np.tile([-p.max_torque, -inf, -inf, 0.0], h)
        self._ubz = np.tile([p.max_torque, inf, inf, inf], h)
        self._lbg = np.tile([0.0, 0.0, -inf, -p.max_speed], h)
        self._ubg = np.tile([0.0, 0.0, p.max_speed, inf], h)

        nlp = {"x": z, "p": x0, "f": cost, "g": g}
        opts: dict[str, Any] = {
            "print_time": False,
            "error_on_fail": False,
            "ipopt.print_level": 0,
            "ipopt.sb": "yes",
            "ipopt.max_iter": max_iter,
            "ipopt.tol": tol,
        }
        cold = ca.nlpsol("pendulum_mpc_cold", "ipopt", nlp, opts)
        if not self._warm_duals:
            return cold, cold
        warm_opts = {
            **opts,
            "ipopt.warm_start_init_point": "yes",
            "ipopt.warm_start_bound_push": 1e-6,
            "ipopt.warm_start_mult_bound_push": 1e-6,
            "ipopt.mu_init": 1e-4,
        }
        return ca.nlpsol("pendulum_mpc_warm", "ipopt", nlp, warm_opts), cold

    def reset(self) -> None:
        """Forget the plan (start of an episode); ``failures`` and ``stats`` are per episode."""
        self._z: np.ndarray | None = None  # last good solution, (4H,)
        self._lam_g: np.ndarray | None = None
        self._lam_z: np.ndarray | None = None
        self._age = 0  # steps since the last good solve
        self.planned_actions: np.ndarray | None = None  # (H,)
        self.predicted_states: np.ndarray | None = None  # (H + 1, 2): x_0 = current state
        self.failures = 0
        self.last_status = None
        self.stats = []

    # ----------------------------------------------------------------- initial guesses
    def _rollout_guess(self, th: float, w: float, policy: str) -> np.ndarray:
        """A dynamically feasible guess: roll the real dynamics under a simple law."""
        p = self.params
        z = np.empty((self.horizon, _NZ))
        for k in range(self.horizon):
            if policy == "plus":
                u = p.max_torque
            elif policy == "minus":
                u = -p.max_torque
            elif policy == "zero":
                u = 0.0
            else:
                u = self._energy_action(th, w)
            th, w = _np_step(th, w, u, p)
            z[k] = (u, th, w, max(0.0, abs(w) - p.max_speed))
        return z.reshape(-1)

    def _energy_action(self, th: float, w: float) -> float:
        """Energy pumping far from the top, a PD law near it; the safe fallback action."""
        p = self.params
        a = 3.0 * p.g / (2.0 * p.l)  # thddot = a sin(th) + b u
        if math.cos(th) > 0.9:
            u = -(12.0 * angle_normalize(th) + 2.5 * w)
        else:
            # E = thdot^2 / 2 + a cos(th) has dE/dt = b u thdot; E = a upright at rest.
            gap = a - (0.5 * w**2 + a * math.cos(th))
            u = p.max_torque * math.copysign(1.0, gap * (w if w != 0.0 else 1.0))
        return float(np.clip(u, -p.max_torque, p.max_torque))

    def _shifted(self, th0: float) -> np.ndarray:
        """The last good plan advanced by ``_age`` steps, as a guess for the current state.

        The tail is padded by rolling the real dynamics on with the last torque (so the guess
        stays feasible), and the angles are moved by whole turns onto the branch of the
        measured ``th0``: observations wrap th to (-pi, pi] while a plan may cross pi.
        """
        p = self.params
        z = self._z.reshape(self.horizon, _NZ)
        z = np.concatenate([z[self._age :], np.empty((self._age, _NZ))])
        for k in range(self.horizon - self._age, self.horizon):
            u, th, w = z[k - 1, 0], z[k - 1, 1], z[k - 1, 2]
            th, w = _np_step(th, w, u, p)
            z[k] = (u, th, w, max(0.0, abs(w) - p.max_speed))
        predicted_th0 = self._z[_NZ * (self._age - 1) + 1]
        z[:, 1] -= 2.0 * math.pi * round((predicted_th0 - th0) / (2.0 * math.pi))
        return z.reshape(-1)

    def _shifted_duals(self, lam: np.ndarray) -> np.ndarray:
        """Multipliers of the last good solve, advanced by ``_age`` stages (tail repeated)."""
        lam = lam.reshape(self.horizon, _NZ)
        pad = np.repeat(lam[-1:], self._age, axis=0)
        return np.concatenate([lam[self._age :], pad]).reshape(-1)

    # ----------------------------------------------------------------------- solving
    def _solve(
        self,
        solver: ca.Function,
        x0: np.ndarray,
        z0: np.ndarray,
        duals: tuple[np.ndarray, np.ndarray] | None,
    ) -> dict[str, Any]:
        kwargs: dict[str, Any] = {
            "x0": z0,
            "p": x0,
            "lbx": self._lbz,
            "ubx": self._ubz,
            "lbg": self._lbg,
            "ubg": self._ubg,
        }
        if duals is not None:
            kwargs["lam_g0"], kwargs["lam_x0"] = duals
        try:
            sol = solver(**kwargs)
            st = solver.stats()
        except RuntimeError as err:  # CasADi raises RuntimeError from IPOPT evaluation errors
            return {"success": False, "status": f"Exception: {err}", "iterations": 0}
        out = {
            "success": bool(st["success"]),
            "status": str(st["return_status"]),
            "iterations": int(st.get("iter_count", 0)),
            "cost": float(sol["f"]),
            "z": np.asarray(sol["x"]).reshape(-1),
        }
        if self._warm_duals:
            out["lam_g"] = np.asarray(sol["lam_g"]).reshape(-1)
            out["lam_z"] = np.asarray(sol["lam_x"]).reshape(-1)
        return out

    def _stuck(self, res: dict[str, Any]) -> bool:
        """A failed solve, or a plan that does not end near the top."""
        return (not res["success"]) or math.cos(res["z"][-_NZ + 1]) < self._cos_stuck

    def plan(self, obs: np.ndarray) -> np.ndarray:
        """Solve for the current observation ``[cos th, sin th, thdot]``; returns ``(H, 1)``."""
        obs = np.asarray(obs, dtype=np.float64).reshape(-1)
        if obs.shape != (3,):
            raise ValueError(f"observation must have 3 entries [cos, sin, thdot], got {obs.shape}")
        if not np.all(np.isfinite(obs)):
            raise ValueError(f"observation contains NaN or inf: {obs}")
        t0 = time.perf_counter()
        th0, w0 = math.atan2(obs[1], obs[0]), float(obs[2])
        x0 = np.array([th0, w0])
        if self._z is not None:
            self._age += 1
            if self._age >= self.horizon:  # the last good plan is used up
                self._z = None
        have_plan = self._z is not None
        shifted = self._shifted(th0) if have_plan else None

        results = []
        if have_plan:
            if self._warm_duals:
                duals = (self._shifted_duals(self._lam_g), self._shifted_duals(self._lam_z))
            else:
                duals = None
            results.append(self._solve(self.solver, x0, shifted, duals))
        elif self.restarts == "never":
            z0 = self._rollout_guess(th0, w0, "zero")
            results.append(self._solve(self._cold_solver, x0, z0, None))
        if self.restarts == "stuck":
            run_cold = not have_plan or self._stuck(results[0])
        else:
            run_cold = self.restarts == "always" or (self.restarts == "first" and not have_plan)
        if run_cold:
            for guess in ("plus", "minus", "energy"):
                z0 = self._rollout_guess(th0, w0, guess)
                results.append(self._solve(self._cold_solver, x0, z0, None))

        good = [r for r in results if r["success"]]
        if good:
            best = min(good, key=lambda r: r["cost"])
            self._z, self._age = best["z"], 0
            if self._warm_duals:
                self._lam_g, self._lam_z = best["lam_g"], best["lam_z"]
            z = best["z"].reshape(self.horizon, _NZ)
            status = best["status"]
        else:
            # Fall back to the last good plan, shifted to now, or to energy pumping.
            self.failures += 1
            z = shifted.reshape(self.horizon, _NZ) if have_plan else None
            status = results[-1]["status"]
        if z is not None:
            self.planned_actions = z[:, 0].copy()
            self.predicted_states = np.vstack([x0, z[:, 1:3]])
        else:
            self.planned_actions = np.full(self.horizon, self._energy_action(th0, w0))
            self.predicted_states = None
        self.last_status = status
        self.stats.append(
            {
                "status": status,
                "success": bool(good),
                "fallback": not good,
                "solves": len(results),
                "iterations": sum(r["iterations"] for r in results),
                "cost": min((r["cost"] for r in good), default=float("nan")),
                "solve_ms": 1e3 * (time.perf_counter() - t0),
            }
        )
        return self.planned_actions.reshape(-1, 1).copy()

    def act(self, obs: np.ndarray) -> np.ndarray:
        """The torque to apply now, ``(1,)`` float32, for an observation ``(3,)``."""
        return self.plan(obs)[0].astype(np.float32)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs = tensordict.get("observation")
        if obs.shape[-1] != 3 or obs.numel() != 3:
            raise ValueError(
                f"CasadiPendulumMPC controls one pendulum: observation must have shape (3,) or "
                f"(1, 3), got {tuple(obs.shape)}"
            )
        action = self.act(obs.detach().cpu().numpy())
        device = self.device if self.device is not None else obs.device
        action = torch.as_tensor(action, dtype=torch.float32, device=device)
        return tensordict.set("action", action.reshape(*obs.shape[:-1], 1))
