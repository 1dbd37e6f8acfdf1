"""The two baselines on the toy plant (``tests/fixtures/toy_plant.py``: any zone count, ambient-only
disturbances): the rule-based controller and the oracle MPC."""

from __future__ import annotations

import numpy as np
import pytest

from emulator.control.mpc import MpcConfig, OracleMpc, heat_to_inputs
from emulator.control.observation import Observation
from emulator.control.rbc import RbcConfig, RuleBasedController
from emulator.loop.comfort import ComfortConfig, comfort_bounds
from emulator.plant.disturbances import Disturbances
from emulator.plant.envelope import Envelope
from emulator.plant.simulator import Building
from tests.fixtures.toy_plant import TS, toy_disturbances, toy_plant


def _observation(env: Envelope, dist: Disturbances, building: Building, k: int, lower, upper, n: int = 32):
    y = building.true_outputs
    return Observation(k=k, time=dist.times[k], y=y.copy(), history=y[None, :].copy(),
                       input_history=building.last_u_applied[None, :].copy(),
                       disturbance_history=dist.measured[k:k + 1].copy(), lower=lower[k:k + n + 1],
                       upper=upper[k:k + n + 1], forecast=dist.measured[k:k + n], state=building.state.copy(),
                       disturbances=dist.values[k:k + n])  # bounds: row 0 = now, rows 1..n, as emulator.loop.harness


def _closed_loop(controller, zone_names, steps: int):
    env, hyd, building = toy_plant(zone_names, noise_sigma_k=0.0)
    dist = toy_disturbances(steps + 32)
    lower, upper = comfort_bounds(env.zone_names, dist.times, config=ComfortConfig())
    building.reset()
    y, viol, gas = [], [], 0.0
    for k in range(steps):
        u = controller.step(_observation(env, dist, building, k, lower, upper))[0]
        assert np.all(u >= hyd.u_min - 1e-9) and np.all(u <= hyd.u_max + 1e-9)
        building.step(u, dist.values[k])
        y.append(building.true_outputs.copy())
        viol.append(np.maximum(lower[k + 1] - building.true_outputs, 0.0))
        gas += building.last_gas_w * TS / 3.6e6
    return np.array(y), np.array(viol), gas


@pytest.mark.parametrize("zones", [("living", "bedroom"), ("a", "b", "c")], ids=["2 zones", "3 unknown zones"])
def test_rbc_holds_the_lower_bound_on_a_plant_it_was_not_tuned_for(zones) -> None:
    env, hyd, _ = toy_plant(zones)
    y, viol, gas = _closed_loop(RuleBasedController(hyd, ts=env.ts), zones, steps=96 * 2)
    late = viol[96:]  # second day: settled
    assert np.all(np.isfinite(y)) and gas > 0
    assert late.max() < 0.5 and late.mean() < 0.05


def test_heating_curve_is_monotone_and_within_limits() -> None:
    env, hyd, _ = toy_plant()
    rbc = RuleBasedController(hyd, ts=env.ts, config=RbcConfig(design_ambient_c=-12.0))
    supplies = [rbc.supply_temperature(t, 21.0) for t in (25.0, 15.0, 5.0, -5.0, -12.0, -20.0)]
    assert supplies == sorted(supplies)
    assert supplies[0] == pytest.approx(max(21.0, hyd.supply_min)) and supplies[-2] == hyd.supply_max
    assert supplies[-1] == hyd.supply_max


def test_rbc_setpoint_looks_ahead_for_preheating() -> None:
    env, hyd, _ = toy_plant()
    rbc = RuleBasedController(hyd, ts=env.ts, config=RbcConfig(preheat_h=1.0, margin_k=0.3))
    lower = np.full((32, 2), 17.0)
    lower[4:, 0] = 21.0  # occupied in 1 h: 4 steps ahead, inside the look-ahead (steps 0..4)
    lower[6:, 1] = 21.0  # occupied in 1.5 h: outside
    np.testing.assert_allclose(rbc.setpoint(lower), [21.3, 17.3])


def test_rbc_config_refuses_bad_values() -> None:
    with pytest.raises(ValueError, match=r"RbcConfig.gain_per_k must be a finite number > 0, got -1"):
        RbcConfig(gain_per_k=-1.0)


def test_heat_to_inputs_delivers_the_requested_heat() -> None:
    env, hyd, _ = toy_plant(("a", "b", "c"))
    t_zone = np.array([20.0, 21.0, 19.5])
    cap = hyd.heat(hyd.u_max, t_zone)
    q = np.array([0.5, 0.1, 0.0]) * cap
    u = heat_to_inputs(hyd, q, t_zone)
    np.testing.assert_allclose(hyd.heat(u, t_zone), q, rtol=1e-6, atol=1e-3)
    assert u[3] == 0.0 and hyd.u_min[0] <= u[0] < hyd.u_max[0]
    # the largest relative demand sets the supply temperature: its valve is (almost) wide open
    assert u[1] == pytest.approx(hyd.m_max[0], rel=1e-6)
    over = heat_to_inputs(hyd, 2.0 * cap, t_zone)
    np.testing.assert_allclose(over, hyd.u_max)


def test_mpc_keeps_the_band_and_uses_less_energy_than_the_rbc() -> None:
    zones = ("living", "bedroom")
    env, hyd, _ = toy_plant(zones)
    mpc = OracleMpc(env, hyd, fallback=RuleBasedController(hyd, ts=env.ts), config=MpcConfig(horizon=32))
    y, viol, gas_mpc = _closed_loop(mpc, zones, steps=96)
    _, _, gas_rbc = _closed_loop(RuleBasedController(hyd, ts=env.ts), zones, steps=96)
    assert not mpc.last_fallback and len(mpc.solve_ms) == 96
    assert viol[8:].max() < 0.1  # after the first 2 h (the initial state may start below the band)
    assert gas_mpc < gas_rbc


def test_mpc_free_response_matches_the_plant() -> None:
    env, hyd, building = toy_plant(noise_sigma_k=0.0)
    dist = toy_disturbances(40)
    mpc = OracleMpc(env, hyd, fallback=RuleBasedController(hyd, ts=env.ts), config=MpcConfig(horizon=8))
    free = mpc.free_response(building.state, dist.values[:8])
    for k in range(8):
        building.step(hyd.u_min, dist.values[k])
        np.testing.assert_allclose(free[k], building.true_outputs, atol=1e-9)


def test_mpc_falls_back_when_the_solver_fails(monkeypatch) -> None:
    env, hyd, building = toy_plant()
    dist = toy_disturbances(40)
    lower, upper = comfort_bounds(env.zone_names, dist.times, config=ComfortConfig())
    mpc = OracleMpc(env, hyd, fallback=RuleBasedController(hyd, ts=env.ts), config=MpcConfig(horizon=8))

    def broken(*args, **kwargs):
        raise RuntimeError("MPC solver clarabel ended with status 'infeasible'")

    monkeypatch.setattr(mpc, "solve", broken)
    u = mpc.step(_observation(env, dist, building, 0, lower, upper, n=8))
    assert mpc.last_fallback and u.shape == (1, hyd.nu)


def test_mpc_judges_each_predicted_output_against_the_bound_of_its_time() -> None:
    """The output after step i is compared with bound row i + 1, up to row N: a band rising at the last row of the
    observation (k + N) reaches the MPC's last constraint, as it reaches the policy's."""
    env, hyd, building = toy_plant()
    dist = toy_disturbances(40)
    n = 8
    lower = np.full((40, env.nz), 17.0)
    lower[n] = 21.0
    upper = np.full((40, env.nz), 26.0)
    mpc = OracleMpc(env, hyd, fallback=RuleBasedController(hyd, ts=env.ts), config=MpcConfig(horizon=n))
    mpc.step(_observation(env, dist, building, 0, lower, upper, n=n))
    constraint = np.asarray(mpc._lower.value).reshape(n, env.nz) - mpc.config.margin_k
    np.testing.assert_allclose(constraint[-1], 21.0)
    np.testing.assert_allclose(constraint[:-1], 17.0)


def test_mpc_config_refuses_an_unknown_solver() -> None:
    with pytest.raises(ValueError, match=r"MpcConfig.solver is 'gurobi'; expected one of \['clarabel', 'scs'\]"):
        MpcConfig(solver="gurobi")
