"""Oracle economic MPC on the true envelope: the reference for what is achievable.

At every step it solves, from the true state and with the true disturbances of the next N steps (a perfect
forecast), the condensed convex QP over the heat to each zone q (N, nz), W:

    minimize    ts/3600/1000/efficiency * sum(q)          (boiler gas, kWh)
              + comfort_weight * ts/3600 * sum(s)           (comfort slack, K h, same bounds as the DPC)
              + regularization * sum((q / q_max)^2)
    subject to  y = y_free + G q,  lower + margin - s <= y <= upper - margin + s,  s >= 0,  (y a variable too:
                                                           G appears once; ~30% faster than substituting it)
                0 <= q <= q_cap                            (what the radiators deliver at max supply and flow)

with y (N, nz) the zone temperatures after each step, ``y_free`` the response to the state and disturbances and
``G`` the (block lower-triangular) response to the heat. The problem is built once with cvxpy parameters (DPP)
and re-solved every step with Clarabel. The first step's heat is then mapped to actuator inputs through the
hydronics model: the lowest supply temperature that delivers the largest demand relative to capacity, then per
zone the mass flow that delivers its heat (both by bisection on ``Hydronics.heat``, so any radiator model works).
"""

from __future__ import annotations

import time as _time
import warnings
from dataclasses import dataclass

import cvxpy as cp
import numpy as np

from emulator.control.config_checks import require_nonnegative
from emulator.control.observation import Observation, bounds_ahead
from emulator.control.rbc import RuleBasedController
from emulator.plant.envelope import Envelope
from emulator.plant.hydronics import Hydronics

__all__ = ["MpcConfig", "OracleMpc", "heat_to_inputs"]

# OSQP was tried: on the built-in house it stops at its iteration limit ('user_limit') within a few steps.
SOLVERS: dict[str, str] = {"clarabel": cp.CLARABEL, "scs": cp.SCS}


@dataclass(frozen=True)
class MpcConfig:
    """Settings of the oracle MPC."""

    horizon: int = 32
    """Prediction horizon N, steps (the same as the DPC policy's)."""
    comfort_weight: float = 100.0
    """Cost of one K h of comfort violation, in kWh of gas: large, so the band is kept whenever possible."""
    regularization: float = 1e-4
    """Weight of sum((q / q_max)^2), kWh; makes the QP strictly convex (a unique, smooth solution)."""
    margin_k: float = 0.05
    """Back-off from the comfort bounds, K (the plant is known exactly, so this only covers rounding)."""
    solver: str = "clarabel"
    """QP solver; one of ``SOLVERS``."""

    def __post_init__(self) -> None:
        if self.horizon < 1:
            raise ValueError(f"MpcConfig.horizon must be >= 1, got {self.horizon}")
        require_nonnegative(self, "comfort_weight", "regularization", "margin_k")
        if self.solver not in SOLVERS:
            raise ValueError(f"MpcConfig.solver is {self.solver!r}; expected one of {sorted(SOLVERS)}")


def _bisect(low: np.ndarray, high: np.ndarray, enough, iterations: int) -> np.ndarray:
    for _ in range(iterations):
        mid = 0.5 * (low + high)
        ok = enough(mid)
        high = np.where(ok, mid, high)
        low = np.where(ok, low, mid)
    return high


def heat_to_inputs(hydronics: Hydronics, q: np.ndarray, t_zone: np.ndarray, *, iterations: int = 40) -> np.ndarray:
    """Actuator inputs u (nu,) = [T_supply degC, m_1..m_nz kg/s] that deliver heat ``q`` (nz,) W at zone
    temperatures ``t_zone`` (nz,) degC, within the actuator limits (demands above capacity get full flow)."""
    u_min, u_max = np.asarray(hydronics.u_min, float), np.asarray(hydronics.u_max, float)
    m_max = u_max[1:]
    q = np.maximum(np.asarray(q, dtype=float), 0.0)
    cap = hydronics.heat(u_max, t_zone)
    demand = np.minimum(q, cap * (1.0 - 1e-9))
    if not np.any(demand > 1e-6 * np.maximum(cap, 1.0)):
        return np.concatenate([[u_min[0]], np.zeros_like(m_max)])

    def supply_enough(supply: np.ndarray) -> np.ndarray:
        return np.all(hydronics.heat(np.concatenate([supply, m_max]), t_zone) >= demand)

    supply = _bisect(np.array([u_min[0]]), np.array([u_max[0]]), supply_enough, iterations)

    def flow_enough(m: np.ndarray) -> np.ndarray:
        return hydronics.heat(np.concatenate([supply, m]), t_zone) >= demand

    flows = _bisect(np.zeros_like(m_max), m_max.copy(), flow_enough, iterations)
    flows = np.where(demand > 0.0, flows, 0.0)
    return np.clip(np.concatenate([supply, flows]), u_min, u_max)


class OracleMpc:
    """Online economic MPC on the true envelope; ``step(obs) -> u_traj`` (1, nu). Falls back to the rule-based
    controller (and says so in ``last_fallback``) if a solve fails. ``solve_ms`` lists every solve's time, ms."""

    name = "mpc"

    def __init__(self, envelope: Envelope, hydronics: Hydronics, *, fallback: RuleBasedController,
                 config: MpcConfig | None = None) -> None:
        self.envelope, self.hydronics, self.fallback = envelope, hydronics, fallback
        self.config = config or MpcConfig()
        self.last_fallback = False
        self.solve_ms: list[float] = []
        self._build()

    def _build(self) -> None:
        env, cfg = self.envelope, self.config
        n, nz = cfg.horizon, env.nz
        A, B, C = (np.asarray(m, dtype=float) for m in (env.A, env.B, env.C))
        # Markov blocks C A^m B, m = 0..N-1; G[i, j] = C A^(i-j) B for j <= i (output after step i from q_j).
        blocks, ab = [], B.copy()
        for _ in range(n):
            blocks.append(C @ ab)
            ab = A @ ab
        self._q_scale = np.maximum(np.asarray(env.q_max, dtype=float), 1.0)
        gain = np.zeros((n * nz, n * nz))
        for i in range(n):
            for j in range(i + 1):
                gain[i * nz:(i + 1) * nz, j * nz:(j + 1) * nz] = blocks[i - j] * self._q_scale[None, :]
        self._efficiency = float(self.hydronics.efficiency)
        hours = env.ts / 3600.0
        self._z = cp.Variable(n * nz, name="heat_fraction", nonneg=True)
        self._s = cp.Variable(n * nz, name="slack_k", nonneg=True)
        self._y_free = cp.Parameter(n * nz, name="y_free")
        self._lower = cp.Parameter(n * nz, name="lower")
        self._upper = cp.Parameter(n * nz, name="upper")
        self._z_max = cp.Parameter(n * nz, name="z_max", nonneg=True)
        # y as its own variable: the dense response G appears once (an equality), the band rows stay sparse.
        y = cp.Variable(n * nz, name="zone_temperature")
        energy_kwh = hours / 1000.0 / self._efficiency * (np.tile(self._q_scale, n) @ self._z)
        objective = (energy_kwh + cfg.comfort_weight * hours * cp.sum(self._s)
                     + cfg.regularization * cp.sum_squares(self._z))
        constraints = [y == self._y_free + gain @ self._z, y >= self._lower - self._s, y <= self._upper + self._s,
                       self._z <= self._z_max]
        self._problem = cp.Problem(cp.Minimize(objective), constraints)
        if not self._problem.is_dcp(dpp=True):
            raise RuntimeError("the MPC problem is not DPP; it would be recompiled at every step")

    def free_response(self, state: np.ndarray, disturbances: np.ndarray) -> np.ndarray:
        """Zone temperatures (N, nz) degC after each of the next N steps with no heating."""
        env = self.envelope
        x = np.asarray(state, dtype=float)
        out = np.empty((self.config.horizon, env.nz))
        for i in range(self.config.horizon):
            x = env.A @ x + env.E @ disturbances[i]
            out[i] = env.C @ x
        return out

    def solve(self, obs: Observation) -> np.ndarray:
        """The optimal heat q (N, nz), W; raises RuntimeError if the solver does not find it."""
        env, cfg, n = self.envelope, self.config, self.config.horizon
        if len(obs.disturbances) < n or len(obs.lower) < n:
            raise ValueError(f"the MPC needs {n} rows of disturbances and bounds, got "
                             f"{len(obs.disturbances)} and {len(obs.lower)}")
        t_zone = env.C @ np.asarray(obs.state, dtype=float)
        cap = self.hydronics.heat(np.asarray(self.hydronics.u_max, float), t_zone)
        # the output after step i is judged against the bound of time k + i + 1, as the policy's is
        lower, upper = bounds_ahead(obs.lower, n), bounds_ahead(obs.upper, n)
        self._y_free.value = self.free_response(obs.state, obs.disturbances[:n]).ravel()
        self._lower.value = (lower + cfg.margin_k).ravel()
        self._upper.value = (upper - cfg.margin_k).ravel()
        self._z_max.value = np.tile(cap / self._q_scale, n)
        started = _time.perf_counter()
        try:
            with warnings.catch_warnings():  # an inaccurate solution is judged by its status below
                warnings.filterwarnings("ignore", message="Solution may be inaccurate", category=UserWarning)
                self._problem.solve(solver=SOLVERS[cfg.solver], warm_start=True)
        except cp.SolverError as exc:
            raise RuntimeError(f"MPC solver {cfg.solver} failed: {exc}") from exc
        finally:
            self.solve_ms.append((_time.perf_counter() - started) * 1000.0)
        if self._problem.status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE) or self._z.value is None:
            raise RuntimeError(f"MPC solver {cfg.solver} ended with status {self._problem.status!r}")
        return np.clip(self._z.value.reshape(n, env.nz), 0.0, None) * self._q_scale

    def step(self, obs: Observation) -> np.ndarray:
        """The action (1, nu) for this step."""
        try:
            q = self.solve(obs)
        except RuntimeError:
            self.last_fallback = True
            return self.fallback.step(obs)
        self.last_fallback = False
        t_zone = self.envelope.C @ np.asarray(obs.state, dtype=float)
        return heat_to_inputs(self.hydronics, q[0], t_zone)[None, :]
