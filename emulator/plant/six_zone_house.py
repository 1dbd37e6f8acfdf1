"""The built-in six-zone house as a thermal resistance-capacitance network, discretized to an :class:`Envelope`.

Two floors of 12 m x 8 m (x: west -> east, y: south -> north), 2.6 m storey height; ground floor: living room (west
half), kitchen (south-east), bathroom (north-east); upper floor: three bedrooms side by side. Walls between zones,
the intermediate floor, the exterior walls, the roof and the ground slab follow from the zone rectangles.

States (``exterior_layers`` = L, ``interior_layers`` = M): per exterior wall segment, roof and slab element L nodes
(15 + 3 + 3 elements), per internal wall and intermediate-floor element M nodes (5 + 6), and per zone one air node and
one furniture / internal-mass node: ``21 L + 11 M + 12`` states, 150 by default (L=5, M=3), 286 for L=12, M=2.

Disturbances (columns of E): ``ambient_temperature`` and ``ground_temperature`` (degC), total irradiance on the four
facades ``solar_north|east|south|west`` and on the roof ``solar_roof`` (W/m2), and the internal gains of each zone
``internal_gains_<zone>`` (W). Constructions and parameters are those of a renovated central-European house; see
docs/emulator.md for the table.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from emulator.plant.envelope import Envelope, discretize

__all__ = [
    "AIR_CHANGE_PER_H",
    "CONSTRUCTIONS",
    "HouseNetwork",
    "Layer",
    "builtin_house",
    "house_network",
    "zone_layout",
]

STOREY_HEIGHT_M = 2.6
AIR_CHANGE_PER_H = 0.4            # effective infiltration + ventilation (after heat recovery), 1/h
AIR_RHO_CP = 1.2 * 1005.0         # volumetric heat capacity of air, J/(m3 K)
FURNITURE_J_PER_M2K = 20e3        # furniture and light internal mass per floor area, J/(m2 K)
FURNITURE_H_W_PER_M2K = 3.5 * 2.0 # surface coefficient x exposed area (2 x floor area), W/(m2 K) per floor m2
DOOR_CONDUCTANCE_W_PER_K = 15.0   # air exchange through (half-)open doors between neighbours on one floor, W/K
WINDOW_U = 1.1                    # double glazing incl. frame, W/(m2 K)
WINDOW_G = 0.5                    # total solar energy transmittance of the glazing
WINDOW_FRAME_FACTOR = 0.7         # glazed fraction of the window area
WINDOW_FRACTION = {"south": 0.25, "east": 0.15, "west": 0.15, "north": 0.10}  # of the gross facade area
WINDOW_SHADING = 0.7              # reveals, overhangs, neighbours, curtains: share of the sun reaching the glazing
SOLAR_ABSORPTANCE = {"wall": 0.6, "roof": 0.7}
ROOF_PITCH_DEG = 35.0
R_SI = 0.13                       # interior surface resistance, m2 K / W
R_SE = 0.04                       # exterior surface resistance, m2 K / W
R_SOIL = 0.5                      # soil between slab and the ground temperature boundary, m2 K / W
DESIGN_AMBIENT_C = -10.0          # radiator sizing: ambient at design conditions, degC
DESIGN_GROUND_C = 8.0             # radiator sizing: ground temperature at design conditions, degC
DESIGN_ZONE_C = 20.0
RADIATOR_OVERSIZE = 1.5           # q_max = 1.5 x the design heat load (room for set-back recovery)
HEATING_CONVECTIVE_FRACTION = 0.7 # radiator heat to the air node; the rest radiates onto the internal mass
SOLAR_TO_AIR_FRACTION = 0.3       # transmitted solar to the air; the rest is absorbed by floor and furniture
GAINS_CONVECTIVE_FRACTION = 0.5


@dataclass(frozen=True)
class Layer:
    """One homogeneous layer of a construction."""

    name: str
    """Material, for the documentation."""
    thickness_m: float
    """Thickness, m."""
    conductivity: float
    """Thermal conductivity, W/(m K)."""
    heat_capacity: float
    """Volumetric heat capacity rho * c, J/(m3 K)."""


# Layers listed from the inside (zone side) out.
CONSTRUCTIONS: dict[str, tuple[Layer, ...]] = {
    "exterior_wall": (
        Layer("gypsum plaster", 0.015, 0.70, 1400 * 1000),
        Layer("sand-lime brick", 0.175, 0.99, 1800 * 1000),
        Layer("EPS insulation", 0.140, 0.035, 20 * 1450),
        Layer("mineral render", 0.010, 0.80, 1600 * 1000),
    ),
    "roof": (
        Layer("gypsum board", 0.0125, 0.25, 900 * 1000),
        Layer("mineral wool between rafters", 0.220, 0.035, 30 * 1030),
        Layer("timber boarding", 0.024, 0.13, 500 * 1600),
    ),
    "ground_slab": (
        Layer("cement screed", 0.060, 1.40, 2000 * 1000),
        Layer("XPS insulation", 0.120, 0.035, 35 * 1450),
        Layer("reinforced concrete", 0.200, 2.30, 2400 * 1000),
    ),
    "intermediate_floor": (
        Layer("cement screed", 0.050, 1.40, 2000 * 1000),
        Layer("impact sound insulation", 0.030, 0.040, 100 * 1030),
        Layer("reinforced concrete", 0.180, 2.30, 2400 * 1000),
        Layer("gypsum plaster", 0.010, 0.70, 1400 * 1000),
    ),
    "internal_wall": (
        Layer("gypsum plaster", 0.010, 0.70, 1400 * 1000),
        Layer("sand-lime brick", 0.115, 0.99, 1800 * 1000),
        Layer("gypsum plaster", 0.010, 0.70, 1400 * 1000),
    ),
}


@dataclass(frozen=True)
class _Zone:
    name: str
    x0: float
    x1: float
    y0: float
    y1: float
    floor: int

    @property
    def area(self) -> float:
        return (self.x1 - self.x0) * (self.y1 - self.y0)


_ZONES = (
    _Zone("living", 0.0, 6.0, 0.0, 8.0, 0),
    _Zone("kitchen", 6.0, 12.0, 0.0, 5.0, 0),
    _Zone("bathroom", 6.0, 12.0, 5.0, 8.0, 0),
    _Zone("bedroom_1", 0.0, 4.0, 0.0, 8.0, 1),
    _Zone("bedroom_2", 4.0, 8.0, 0.0, 8.0, 1),
    _Zone("bedroom_3", 8.0, 12.0, 0.0, 8.0, 1),
)


def zone_layout() -> dict[str, dict[str, float]]:
    """Floor area (m2), volume (m3) and floor index of each built-in zone, for documentation and plots."""
    return {z.name: {"floor_area_m2": z.area, "volume_m3": z.area * STOREY_HEIGHT_M, "floor": z.floor}
            for z in _ZONES}


def _slice(layers: tuple[Layer, ...], nodes: int) -> tuple[np.ndarray, np.ndarray]:
    """Split a construction into ``nodes`` slices of equal heat capacity.

    Returns ``(r, c)``: r (nodes + 1,) resistances in m2 K/W from the inner surface to node 0, between nodes, and
    from the last node to the outer surface; c (nodes,) capacities in J/(m2 K).
    """
    fine = 200  # sub-slices per layer
    d_r = np.concatenate([np.full(fine, layer.thickness_m / layer.conductivity / fine) for layer in layers])
    d_c = np.concatenate([np.full(fine, layer.thickness_m * layer.heat_capacity / fine) for layer in layers])
    cum_r = np.concatenate([[0.0], np.cumsum(d_r)])
    cum_c = np.concatenate([[0.0], np.cumsum(d_c)])
    total_c = cum_c[-1]
    node_r = np.interp(total_c * (np.arange(nodes) + 0.5) / nodes, cum_c, cum_r)
    r = np.diff(np.concatenate([[0.0], node_r, [cum_r[-1]]]))
    return r, np.full(nodes, total_c / nodes)


class _Network:
    """Continuous-time RC network assembly: ``C_i dT_i/dt = sum_j G_ij (T_j - T_i) + inputs``."""

    def __init__(self, nd: int, nz: int) -> None:
        self.capacity: list[float] = []
        self.links: list[tuple[int, int, float]] = []
        self.bounds: list[tuple[int, int, float]] = []   # node, disturbance column, conductance
        self.heat_d: list[tuple[int, int, float]] = []   # node, disturbance column, W per unit
        self.heat_q: list[tuple[int, int, float]] = []   # node, zone, fraction
        self.nd, self.nz = nd, nz

    def node(self, capacity: float) -> int:
        self.capacity.append(capacity)
        return len(self.capacity) - 1

    def construction(self, layers: tuple[Layer, ...], nodes: int, area: float, inner: int,
                     *, outer_node: int | None = None, outer_bound: int | None = None, extra_r: float = 0.0,
                     r_outer_surface: float = R_SI, solar: tuple[int, float] | None = None) -> None:
        """Add a layered element of ``area`` m2 between node ``inner`` and a node or a boundary temperature."""
        r, c = _slice(layers, nodes)
        ids = [self.node(ci * area) for ci in c]
        self.links.append((inner, ids[0], area / (R_SI + r[0])))
        for k in range(nodes - 1):
            self.links.append((ids[k], ids[k + 1], area / r[k + 1]))
        r_last = r[-1] + r_outer_surface + extra_r
        if outer_node is not None:
            self.links.append((ids[-1], outer_node, area / r_last))
        elif outer_bound is not None:
            self.bounds.append((ids[-1], outer_bound, area / r_last))
        if solar is not None:  # absorbed at the outer surface; the share reaching the last node (sol-air model)
            column, absorptance = solar
            self.heat_d.append((ids[-1], column, absorptance * area * r_outer_surface / r_last))

    def continuous(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        n = len(self.capacity)
        a, b, e = np.zeros((n, n)), np.zeros((n, self.nz)), np.zeros((n, self.nd))
        for i, j, g in self.links:
            a[i, i] -= g
            a[j, j] -= g
            a[i, j] += g
            a[j, i] += g
        for i, k, g in self.bounds:
            a[i, i] -= g
            e[i, k] += g
        for i, k, w in self.heat_d:
            e[i, k] += w
        for i, z, f in self.heat_q:
            b[i, z] += f
        inv_c = 1.0 / np.asarray(self.capacity)[:, None]
        return a * inv_c, b * inv_c, e * inv_c


def _overlap(a0: float, a1: float, b0: float, b1: float) -> float:
    return max(0.0, min(a1, b1) - max(a0, b0))


@dataclass(frozen=True)
class HouseNetwork:
    """The built-in house as a continuous-time model ``dx/dt = a x + b q + e d``, ``y = c x`` (degC, W, per s)."""

    a: np.ndarray
    """(nx, nx) 1/s."""
    b: np.ndarray
    """(nx, nz) K/(s W)."""
    e: np.ndarray
    """(nx, nd) per second, per disturbance unit."""
    c: np.ndarray
    """(nz, nx) picks the zone air nodes."""
    capacity: np.ndarray
    """(nx,) heat capacity of each node, J/K."""
    q_max: np.ndarray
    """(nz,) radiator nominal power, W."""
    zone_names: tuple[str, ...]
    """(nz,) zone names."""
    disturbance_names: tuple[str, ...]
    """(nd,) disturbance names."""
    ambient_index: int
    """Column of the outdoor air temperature."""
    temperature_disturbances: tuple[int, ...]
    """Temperature-valued disturbance columns (ambient, ground)."""


def house_network(*, exterior_layers: int = 5, interior_layers: int = 3) -> HouseNetwork:
    """The built-in house in continuous time (``21 L + 11 M + 12`` states, 150 by default).

    ``exterior_layers`` (L) nodes per exterior wall, roof and slab element; ``interior_layers`` (M) per internal
    wall and intermediate floor. Radiators are sized at ``RADIATOR_OVERSIZE`` x the steady design heat load.
    """
    for name, value in (("exterior_layers", exterior_layers), ("interior_layers", interior_layers)):
        if value < 1:
            raise ValueError(f"{name} must be >= 1, got {value}")
    zones = _ZONES
    nz = len(zones)
    facades = ("north", "east", "south", "west")
    d_names = ("ambient_temperature", "ground_temperature", *(f"solar_{f}" for f in facades), "solar_roof",
               *(f"internal_gains_{z.name}" for z in zones))
    col = {name: k for k, name in enumerate(d_names)}
    net = _Network(len(d_names), nz)
    air = [net.node(AIR_RHO_CP * z.area * STOREY_HEIGHT_M) for z in zones]
    mass = [net.node(FURNITURE_J_PER_M2K * z.area) for z in zones]
    x_max = max(z.x1 for z in zones)
    y_max = max(z.y1 for z in zones)
    top = max(z.floor for z in zones)
    for i, z in enumerate(zones):
        a, m, h = air[i], mass[i], STOREY_HEIGHT_M
        net.links.append((a, m, FURNITURE_H_W_PER_M2K * z.area))
        net.bounds.append((a, col["ambient_temperature"], AIR_CHANGE_PER_H / 3600.0 * AIR_RHO_CP * z.area * h))
        net.heat_q += [(a, i, HEATING_CONVECTIVE_FRACTION), (m, i, 1.0 - HEATING_CONVECTIVE_FRACTION)]
        gains = col[f"internal_gains_{z.name}"]
        net.heat_d += [(a, gains, GAINS_CONVECTIVE_FRACTION), (m, gains, 1.0 - GAINS_CONVECTIVE_FRACTION)]
        sides = {"south": (z.y0 == 0.0, z.x1 - z.x0), "north": (z.y1 == y_max, z.x1 - z.x0),
                 "west": (z.x0 == 0.0, z.y1 - z.y0), "east": (z.x1 == x_max, z.y1 - z.y0)}
        for facade, (exposed, length) in sides.items():
            if not exposed:
                continue
            gross = length * h
            window = WINDOW_FRACTION[facade] * gross
            net.construction(CONSTRUCTIONS["exterior_wall"], exterior_layers, gross - window, a,
                             outer_bound=col["ambient_temperature"], r_outer_surface=R_SE,
                             solar=(col[f"solar_{facade}"], SOLAR_ABSORPTANCE["wall"]))
            net.bounds.append((a, col["ambient_temperature"], WINDOW_U * window))
            transmitted = WINDOW_G * WINDOW_FRAME_FACTOR * WINDOW_SHADING * window
            net.heat_d += [(a, col[f"solar_{facade}"], SOLAR_TO_AIR_FRACTION * transmitted),
                           (m, col[f"solar_{facade}"], (1.0 - SOLAR_TO_AIR_FRACTION) * transmitted)]
        if z.floor == 0:
            net.construction(CONSTRUCTIONS["ground_slab"], exterior_layers, z.area, a,
                             outer_bound=col["ground_temperature"], r_outer_surface=0.0, extra_r=R_SOIL)
        if z.floor == top:
            roof_area = z.area / np.cos(np.radians(ROOF_PITCH_DEG))
            net.construction(CONSTRUCTIONS["roof"], exterior_layers, roof_area, a,
                             outer_bound=col["ambient_temperature"], r_outer_surface=R_SE,
                             solar=(col["solar_roof"], SOLAR_ABSORPTANCE["roof"]))
    for i, zi in enumerate(zones):
        for j, zj in enumerate(zones):
            if zj.floor == zi.floor and j > i:
                shared = (_overlap(zi.y0, zi.y1, zj.y0, zj.y1) if zi.x1 == zj.x0 or zj.x1 == zi.x0 else 0.0) + \
                         (_overlap(zi.x0, zi.x1, zj.x0, zj.x1) if zi.y1 == zj.y0 or zj.y1 == zi.y0 else 0.0)
                if shared > 0.0:
                    net.construction(CONSTRUCTIONS["internal_wall"], interior_layers, shared * STOREY_HEIGHT_M,
                                     air[i], outer_node=air[j])
                    net.links.append((air[i], air[j], DOOR_CONDUCTANCE_W_PER_K))
            if zj.floor == zi.floor + 1:
                area = _overlap(zi.x0, zi.x1, zj.x0, zj.x1) * _overlap(zi.y0, zi.y1, zj.y0, zj.y1)
                if area > 0.0:  # layers listed from the upper zone's floor surface down to the lower zone's ceiling
                    net.construction(CONSTRUCTIONS["intermediate_floor"], interior_layers, area, air[j],
                                     outer_node=air[i])
    a_c, b_c, e_c = net.continuous()
    c = np.zeros((nz, a_c.shape[0]))
    c[np.arange(nz), air] = 1.0
    return HouseNetwork(
        a=a_c, b=b_c, e=e_c, c=c, capacity=np.asarray(net.capacity),
        q_max=RADIATOR_OVERSIZE * _design_load(a_c, b_c, e_c, c, col),
        zone_names=tuple(z.name for z in zones), disturbance_names=d_names,
        ambient_index=col["ambient_temperature"],
        temperature_disturbances=(col["ambient_temperature"], col["ground_temperature"]),
    )


def builtin_house(*, ts: float = 900.0, exterior_layers: int = 5, interior_layers: int = 3) -> Envelope:
    """The built-in six-zone house discretized (zero-order hold) at ``ts`` s; 150 states by default.

    Layer counts as in :func:`house_network`; x0 = 20 degC everywhere.
    """
    net = house_network(exterior_layers=exterior_layers, interior_layers=interior_layers)
    a_d, be = discretize(net.a, np.hstack([net.b, net.e]), ts=ts)
    nz = net.b.shape[1]
    return Envelope(
        A=a_d, B=be[:, :nz], E=be[:, nz:], C=net.c, ts=float(ts), zone_names=net.zone_names,
        disturbance_names=net.disturbance_names, ambient_index=net.ambient_index, q_max=net.q_max,
        x0=np.full(net.a.shape[0], DESIGN_ZONE_C), temperature_disturbances=net.temperature_disturbances,
    )


def _design_load(a: np.ndarray, b: np.ndarray, e: np.ndarray, c: np.ndarray, col: dict[str, int]) -> np.ndarray:
    """(nz,) steady heat per zone, W, holding every zone at DESIGN_ZONE_C at design ambient, no sun, no gains."""
    d = np.zeros(e.shape[1])
    d[col["ambient_temperature"]] = DESIGN_AMBIENT_C
    d[col["ground_temperature"]] = DESIGN_GROUND_C
    # steady state x = -a^-1 (b q + e d); solve c x = DESIGN_ZONE_C for q
    gain = c @ np.linalg.solve(-a, b)
    free = c @ np.linalg.solve(-a, e @ d)
    return np.linalg.solve(gain, np.full(c.shape[0], DESIGN_ZONE_C) - free)
