"""Physics sanity of the built-in house, the radiators and the plant."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.integrate

from emulator.plant.envelope import Envelope, discretize
from emulator.plant.hydronics import WATER_CP, Hydronics, HydronicsError
from emulator.plant.simulator import Building, BuildingError
from emulator.plant.six_zone_house import (
    DESIGN_AMBIENT_C,
    DESIGN_GROUND_C,
    DESIGN_ZONE_C,
    RADIATOR_OVERSIZE,
    builtin_house,
    house_network,
)


@pytest.fixture(scope="module")
def house() -> Envelope:
    return builtin_house()


@pytest.fixture(scope="module")
def hydronics(house: Envelope) -> Hydronics:
    return Hydronics.for_envelope(house)


def _uniform_weather(env: Envelope, temperature: float) -> np.ndarray:
    """(nd,) every temperature-valued disturbance at ``temperature``, no sun, no internal gains."""
    d = np.zeros(env.nd)
    d[list(env.temperature_disturbances)] = temperature
    return d


def test_builtin_house_size(house: Envelope) -> None:
    assert house.nx == 150 and house.nz == 6 and house.nd == 13
    assert house.zone_names == ("living", "kitchen", "bathroom", "bedroom_1", "bedroom_2", "bedroom_3")
    assert house.disturbance_names[house.ambient_index] == "ambient_temperature"
    assert builtin_house(exterior_layers=12, interior_layers=2).nx == 286


def test_uniform_boundary_temperature_is_a_steady_state(house: Envelope) -> None:
    d = _uniform_weather(house, 7.0)
    x_ss = np.linalg.solve(np.eye(house.nx) - house.A, house.E @ d)
    np.testing.assert_allclose(x_ss, 7.0, atol=1e-8)


def test_heating_off_relaxes_toward_ambient(house: Envelope, hydronics: Hydronics) -> None:
    building = Building(house, hydronics, noise_sigma_k=0.0)
    building.reset(np.full(house.nx, 21.0))
    steps = 96 * 20
    u = np.tile(np.r_[40.0, np.zeros(house.nz)], (steps, 1))
    trajectory = building.simulate(u, np.tile(_uniform_weather(house, 0.0), (steps, 1)))
    gap = trajectory.true_outputs  # distance to the 0 degC ambient
    assert np.all(np.diff(gap.max(axis=1)) <= 1e-9)
    assert np.all(gap[-1] < 0.5 * 21.0) and np.all(gap[-1] > 0.0)
    assert np.all(trajectory.heat_w == 0.0)


@pytest.mark.parametrize("which", ["supply", "flow"])
def test_more_supply_temperature_or_flow_gives_warmer_zones(house: Envelope, hydronics: Hydronics,
                                                            which: str) -> None:
    steps = 96
    finals = []
    for level in (0.3, 0.6, 1.0):
        building = Building(house, hydronics, noise_sigma_k=0.0)
        building.reset(np.full(house.nx, 15.0))
        supply = 30.0 + 50.0 * level if which == "supply" else 60.0
        flow = hydronics.m_max * (level if which == "flow" else 0.5)
        u = np.tile(np.r_[supply, flow], (steps, 1))
        finals.append(building.simulate(u, np.tile(_uniform_weather(house, 0.0), (steps, 1))).true_outputs[-1])
    assert np.all(finals[1] > finals[0] + 0.1) and np.all(finals[2] > finals[1] + 0.1)


def test_q_max_is_delivered_at_nominal_conditions(house: Envelope, hydronics: Hydronics) -> None:
    u = np.r_[70.0, hydronics.m_max]
    np.testing.assert_allclose(hydronics.heat(u, np.full(house.nz, 20.0)), house.q_max, rtol=1e-12)
    np.testing.assert_allclose(hydronics.return_temperature(u, np.full(house.nz, 20.0)), 50.0, rtol=1e-12)
    assert hydronics.u_min.tolist() == [20.0] + [0.0] * 6
    assert hydronics.u_max[0] == 80.0 and np.allclose(hydronics.u_max[1:], house.q_max / (WATER_CP * 20.0))


def test_no_heat_without_flow_or_with_cold_supply(hydronics: Hydronics) -> None:
    zones = np.full(6, 21.0)
    assert np.all(hydronics.heat(np.r_[80.0, np.zeros(6)], zones) == 0.0)
    assert np.all(hydronics.heat(np.r_[20.0, hydronics.m_max], zones) == 0.0)
    heat = hydronics.heat(np.r_[60.0, hydronics.m_max * np.array([0, 1, 0, 1, 0, 1])], zones)
    assert np.all(heat[[0, 2, 4]] == 0.0) and np.all(heat[[1, 3, 5]] > 0.0)


def test_return_temperature_lies_between_zone_and_supply(hydronics: Hydronics) -> None:
    rng = np.random.default_rng(1)
    u = np.column_stack([rng.uniform(25, 80, 200), rng.uniform(0.05, 1, (200, 6)) * hydronics.m_max])
    zones = rng.uniform(10, 24, (200, 6))
    ret = hydronics.return_temperature(u, zones)
    assert np.all(ret < u[:, :1]) and np.all(ret > zones)
    np.testing.assert_allclose(hydronics.heat(u, zones), u[:, 1:] * WATER_CP * (u[:, :1] - ret), rtol=1e-9)


def test_clip_counts_clipped_entries(hydronics: Hydronics) -> None:
    applied, clipped = hydronics.clip(np.r_[95.0, -0.1, 10.0, hydronics.m_max[2:] / 2])
    assert clipped == 3
    assert applied[0] == 80.0 and applied[1] == 0.0 and applied[2] == hydronics.m_max[1]
    with pytest.raises(HydronicsError, match="last dimension nu=7"):
        hydronics.clip(np.zeros(3))


def test_discretization_matches_fine_step_integration() -> None:
    rng = np.random.default_rng(0)
    a = -np.diag(rng.uniform(1e-4, 1e-2, 5)) + rng.uniform(0, 1e-4, (5, 5))
    b = rng.normal(size=(5, 2))
    w = np.array([0.3, -1.2])
    x0 = rng.normal(size=5)
    a_d, b_d = discretize(a, b, ts=900.0)
    exact = scipy.integrate.solve_ivp(lambda _t, x: a @ x + b @ w, (0.0, 900.0), x0, rtol=1e-11, atol=1e-12).y[:, -1]
    np.testing.assert_allclose(a_d @ x0 + b_d @ w, exact, rtol=1e-7, atol=1e-9)


def test_step_and_simulate_agree_and_book_keep(house: Envelope, hydronics: Hydronics) -> None:
    rng = np.random.default_rng(3)
    steps = 50
    u = np.column_stack([rng.uniform(10, 90, steps), rng.uniform(-0.01, 1.2, (steps, 6)) * hydronics.m_max])
    d = np.tile(_uniform_weather(house, 2.0), (steps, 1))
    stepped = Building(house, hydronics, seed=5)
    ys = np.array([stepped.step(u[k], d[k]) for k in range(steps)])
    batch = Building(house, hydronics, seed=5)
    trajectory = batch.simulate(u, d)
    np.testing.assert_allclose(trajectory.outputs, ys, atol=1e-10)
    np.testing.assert_allclose(batch.state, stepped.state, atol=1e-10)
    assert batch.clipped_entries == stepped.clipped_entries == int(np.count_nonzero(hydronics.clip(u)[0] != u))
    assert stepped.last_gas_w == pytest.approx(stepped.last_heat_w.sum() / hydronics.efficiency)
    noise = ys - trajectory.true_outputs
    assert 0.03 < noise.std() < 0.07  # sigma 0.05 K


def test_building_rejects_bad_disturbance_row(house: Envelope, hydronics: Hydronics) -> None:
    building = Building(house, hydronics)
    with pytest.raises(BuildingError, match=r"d finite \(nd,\) = \(13,\), got shapes \(7,\), \(4,\)"):
        building.step(np.r_[50.0, np.zeros(6)], np.zeros(4))


def test_energy_enters_the_house_once() -> None:
    net = house_network()
    names = net.disturbance_names
    watts_b = net.capacity[:, None] * net.b  # W into each node per W of radiator heat
    np.testing.assert_allclose(watts_b.sum(axis=0), 1.0, rtol=1e-12)
    watts_e = net.capacity[:, None] * net.e
    gains = [i for i, n in enumerate(names) if n.startswith("internal_gains_")]
    np.testing.assert_allclose(watts_e[:, gains].sum(axis=0), 1.0, rtol=1e-12)
    south = watts_e[:, names.index("solar_south")].sum()  # effective aperture, m2: windows + absorbed on walls
    assert 3.0 < south < 15.0 and south > watts_e[:, names.index("solar_north")].sum()


def test_radiators_are_sized_at_one_and_a_half_design_loads() -> None:
    net = house_network()
    d = np.zeros(net.e.shape[1])
    d[net.disturbance_names.index("ambient_temperature")] = DESIGN_AMBIENT_C
    d[net.disturbance_names.index("ground_temperature")] = DESIGN_GROUND_C
    x_ss = np.linalg.solve(-net.a, net.b @ (net.q_max / RADIATOR_OVERSIZE) + net.e @ d)
    np.testing.assert_allclose(net.c @ x_ss, DESIGN_ZONE_C, atol=1e-8)
    assert 3000.0 < net.q_max.sum() / RADIATOR_OVERSIZE < 9000.0  # 192 m2 renovated house: 15-45 W/m2 at -10 degC
