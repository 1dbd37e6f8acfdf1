"""The linear thermal envelope ``x[k+1] = A x[k] + B q[k] + E d[k]``, ``y = C x``, and its ``.npz`` file format.

Errors: :class:`EnvelopeError` (a ``ValueError``) for every bad envelope or envelope file; the message names the
field or key and gives what was expected and what was found.

File format (``load_envelope`` / ``save_envelope``), one ``.npz`` with keys:

* ``A`` (nx, nx), ``B`` (nx, nz) heat flow into each zone in W, ``E`` (nx, nd), ``C`` (nz, nx) zone air temperatures;
* ``continuous`` (bool): true = continuous-time matrices (per second), discretized by zero-order hold at the
  emulator's sampling time; false = discrete, and ``ts`` (float, s) must equal the emulator's sampling time;
* ``temperature_unit`` ("C" or "K"): unit of the states, the outputs and every temperature-valued disturbance;
* ``ambient_index`` (int): the disturbance column holding the outdoor air temperature;
* ``q_max`` (nz,): nominal heating power per zone, W (sizes the radiators);
* optional ``x0`` (nx,) initial state (default: 20 degC everywhere), ``zone_names`` (nz,), ``disturbance_names``
  (nd,), ``temperature_disturbances`` (indices of the temperature-valued disturbance columns; default: only
  ``ambient_index``).

A file in K is converted to degC at load. That is exact only if the model is a thermal network, i.e. a common
temperature offset of every state and every temperature-valued disturbance is a steady state; the loader checks it
relative to the size of each row (an exporter such as Dymola balances the rows of a linearisation to about 1e-5 of
their entries; a model that is not a thermal network is off by percent): each |row sum| of (A - I) (continuous: A)
plus the temperature-valued columns of E must be at most 1e-4 of the sum of the |entries| of that row. The residual
that passes would bias the zones by C (I - A)^-1 r * 273.15 after the shift to degC; the loader removes it from A's
diagonal (exact balance, dynamics unchanged to that precision) and says so on stderr with the bias it avoided.
"""

from __future__ import annotations

import re
import sys
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import scipy.linalg

__all__ = [
    "KELVIN_OFFSET",
    "Envelope",
    "EnvelopeError",
    "discretize",
    "load_envelope",
    "save_envelope",
]

KELVIN_OFFSET = 273.15
_REQUIRED_KEYS = ("A", "B", "E", "C", "continuous", "temperature_unit", "ambient_index", "q_max")
_TS_TOLERANCE_S = 1e-6
_NETWORK_TOLERANCE = 1e-3
"""Largest |row sum| of (A - I) plus the temperature columns of E accepted for a degC envelope (a thermal network
has 0; a file in K needs 1e-6 to be converted exactly); continuous matrices labelled discrete give ~1."""
_KELVIN_RELATIVE_TOLERANCE = 1e-4
"""Largest |row sum| of (A - I) plus the temperature columns of E, relative to the sum of the |entries| of its row,
accepted for a file in K (an export's rounding is ~1e-5; a model that is not a thermal network is off by percent)."""
_REPORTED_BIAS_K = 1e-3
"""A removed residual whose steady-state zone bias reaches this is reported on stderr, K."""
_MAX_RISE_K = 500.0
"""Largest accepted steady-state rise of a zone over the outdoor temperature with every zone heated at q_max, K:
far above any building, far below what a unit error (kW for W, B per kJ) gives."""
_NAME = re.compile(r"[^\[\]:,\s](?:[^\[\]:,]*[^\[\]:,\s])?")
"""A zone name: non-empty, no brackets, colons or commas (it names dataset columns), no surrounding spaces."""


class EnvelopeError(ValueError):
    """An envelope or envelope file is malformed; the message names the key and what was expected."""


@dataclass(frozen=True)
class Envelope:
    """Linear RC envelope ``x[k+1] = A x[k] + B q[k] + E d[k]``, ``y = C x``; discrete time at ``ts``; temperatures
    in degC internally (a file in K is converted at load)."""

    A: np.ndarray
    """(nx, nx) discrete state transition over one step ``ts``."""
    B: np.ndarray
    """(nx, nz) response to the heat flow into each zone, per W."""
    E: np.ndarray
    """(nx, nd) response to the disturbances (their units: degC, W/m2, W)."""
    C: np.ndarray
    """(nz, nx) zone air temperatures from the state."""
    ts: float
    """Sampling time, s."""
    zone_names: tuple[str, ...]
    """(nz,) zone names, in the order of the columns of B and the rows of C."""
    disturbance_names: tuple[str, ...]
    """(nd,) disturbance names, in the order of the columns of E."""
    ambient_index: int
    """Column of E that is the outdoor air temperature, degC."""
    q_max: np.ndarray
    """(nz,) nominal heating power per zone, W (radiator sizing)."""
    x0: np.ndarray
    """(nx,) initial state, degC."""
    temperature_disturbances: tuple[int, ...] = field(default=())
    """Indices of temperature-valued disturbance columns (converted K -> degC when a file is in K); default: ambient."""
    source_temperature_unit: str = "C"
    """Unit the envelope was given in ("C" or "K"); its disturbance files use the same unit."""

    def __post_init__(self) -> None:
        for name in ("A", "B", "E", "C", "q_max", "x0"):
            object.__setattr__(self, name, np.asarray(getattr(self, name), dtype=float))
        if not self.temperature_disturbances:
            object.__setattr__(self, "temperature_disturbances", (int(self.ambient_index),))
        _validate(self)

    @property
    def nx(self) -> int:
        """Number of states."""
        return int(self.A.shape[0])

    @property
    def nz(self) -> int:
        """Number of zones (heat inputs and outputs)."""
        return int(self.B.shape[1])

    @property
    def nd(self) -> int:
        """Number of disturbances."""
        return int(self.E.shape[1])


def _validate(env: Envelope) -> None:
    """Raise :class:`EnvelopeError` naming the first inconsistent field."""
    if env.A.ndim != 2 or env.A.shape[0] != env.A.shape[1] or env.A.shape[0] == 0:
        raise EnvelopeError(f"A must be a non-empty square (nx, nx) matrix, got shape {env.A.shape}")
    nx = env.A.shape[0]
    if env.B.ndim != 2 or env.B.shape[0] != nx or env.B.shape[1] == 0:
        raise EnvelopeError(f"B must have shape (nx, nz) = ({nx}, nz >= 1), got {env.B.shape}")
    nz = env.B.shape[1]
    if env.E.ndim != 2 or env.E.shape[0] != nx or env.E.shape[1] == 0:
        raise EnvelopeError(f"E must have shape (nx, nd) = ({nx}, nd >= 1), got {env.E.shape}")
    nd = env.E.shape[1]
    if env.C.shape != (nz, nx):
        raise EnvelopeError(f"C must have shape (nz, nx) = ({nz}, {nx}), got {env.C.shape}")
    if env.q_max.shape != (nz,):
        raise EnvelopeError(f"q_max must have shape (nz,) = ({nz},), got {env.q_max.shape}")
    if env.x0.shape != (nx,):
        raise EnvelopeError(f"x0 must have shape (nx,) = ({nx},), got {env.x0.shape}")
    for name in ("A", "B", "E", "C", "q_max", "x0"):
        if not np.all(np.isfinite(getattr(env, name))):
            raise EnvelopeError(f"{name} must be finite, found NaN or inf")
    if not np.all(env.q_max > 0):
        raise EnvelopeError(f"q_max must be > 0 W for every zone, got {env.q_max.tolist()}")
    if not (env.ts > 0 and np.isfinite(env.ts)):
        raise EnvelopeError(f"ts must be a positive number of seconds, got {env.ts}")
    if len(env.zone_names) != nz or len(set(env.zone_names)) != nz:
        raise EnvelopeError(f"zone_names must be {nz} distinct names, got {list(env.zone_names)}")
    if len(env.disturbance_names) != nd or len(set(env.disturbance_names)) != nd:
        raise EnvelopeError(f"disturbance_names must be {nd} distinct names, got {list(env.disturbance_names)}")
    if not 0 <= env.ambient_index < nd:
        raise EnvelopeError(f"ambient_index must be in [0, {nd}), got {env.ambient_index}")
    bad = [i for i in env.temperature_disturbances if not 0 <= i < nd]
    if bad:
        raise EnvelopeError(f"temperature_disturbances must be column indices in [0, {nd}), got {bad}")
    if env.source_temperature_unit not in ("C", "K"):
        raise EnvelopeError(f"temperature_unit must be 'C' or 'K', got {env.source_temperature_unit!r}")
    bad_names = [n for n in env.zone_names if not _NAME.fullmatch(n)]
    if bad_names:
        raise EnvelopeError(f"zone_names must be non-empty and free of '[', ']', ':', ',' and surrounding spaces "
                            f"(they name dataset columns 'y:<zone>[degC]'), got {bad_names}")
    radius = float(np.max(np.abs(np.linalg.eigvals(env.A))))
    if radius >= 1.0:
        raise EnvelopeError(f"A must be stable (spectral radius < 1 in discrete time), got {radius:.6g}")
    _check_offset_invariant(env.A, env.E, env.temperature_disturbances, tolerance=_NETWORK_TOLERANCE)
    cooling = env.B < -1e-9 * np.max(np.abs(env.B))  # noqa: SIM300 - negatives beyond an exporter's rounding
    if cooling.any():
        row, zone = (int(v) for v in np.argwhere(cooling)[0])
        raise EnvelopeError(f"B must be >= 0 (heat into a zone warms, never cools, a state), got B[{row}, {zone}] = "
                            f"{env.B[row, zone]:.3g} for zone {env.zone_names[zone]!r}")
    gain = env.C @ np.linalg.solve(np.eye(env.nx) - env.A, env.B)  # (nz, nz) steady-state K per W
    weak = [env.zone_names[i] for i in range(nz) if not gain[i, i] > 0]
    if weak:
        raise EnvelopeError(f"heating a zone must warm it at steady state (C (I - A)^-1 B has a positive diagonal); "
                            f"it does not for {weak}: check B and C (a zero row of C, a zero column of B)")
    rise = gain @ env.q_max
    worst = int(np.argmax(rise))
    if rise[worst] > _MAX_RISE_K:
        raise EnvelopeError(f"q_max heats zone {env.zone_names[worst]!r} {rise[worst]:.3g} K above the outdoor "
                            f"temperature at steady state (every zone at q_max); expected < {_MAX_RISE_K:g} K: is "
                            f"q_max in W and B per W?")


def discretize(a: np.ndarray, b: np.ndarray, *, ts: float) -> tuple[np.ndarray, np.ndarray]:
    """Zero-order-hold discretization of ``dx/dt = a x + b w`` over ``ts`` seconds: returns ``(A, B)``.

    ``a`` (nx, nx) per second, ``b`` (nx, nw); exact for inputs held constant over each step.
    """
    nx, nw = b.shape
    block = np.zeros((nx + nw, nx + nw))
    block[:nx, :nx] = a * ts
    block[:nx, nx:] = b * ts
    phi = scipy.linalg.expm(block)
    return phi[:nx, :nx], phi[:nx, nx:]


def save_envelope(envelope: Envelope, path: Path) -> None:
    """Write ``envelope`` as a discrete-time ``.npz`` in degC (the format of :func:`load_envelope`)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(
        path,
        A=envelope.A, B=envelope.B, E=envelope.E, C=envelope.C,
        continuous=np.array(False), ts=np.array(envelope.ts), temperature_unit=np.array("C"),
        ambient_index=np.array(envelope.ambient_index), q_max=envelope.q_max, x0=envelope.x0,
        zone_names=np.array(envelope.zone_names), disturbance_names=np.array(envelope.disturbance_names),
        temperature_disturbances=np.array(envelope.temperature_disturbances, dtype=int),
    )


def _read_npz(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise EnvelopeError(f"envelope file {str(path)!r} does not exist; expected an .npz file")
    try:
        with np.load(path, allow_pickle=False) as data:
            return {key: data[key] for key in data.files}
    except (OSError, ValueError, zipfile.BadZipFile) as exc:
        raise EnvelopeError(f"envelope file {str(path)!r} is not a readable .npz archive ({exc})") from None


def _matrix(raw: dict[str, Any], key: str) -> np.ndarray:
    value = np.asarray(raw[key])
    if value.dtype.kind not in "biuf":
        raise EnvelopeError(f"key {key!r} must be numeric, got dtype {value.dtype}")
    value = value.astype(float)
    if not np.all(np.isfinite(value)):
        raise EnvelopeError(f"key {key!r} must be finite, found {int(np.sum(~np.isfinite(value)))} NaN/inf entries")
    return value


def _scalar(raw: dict[str, Any], key: str, kinds: str, expected: str) -> Any:
    """The 0-d value of ``key`` as a Python scalar, its dtype kind one of ``kinds`` (numpy's letters)."""
    value = np.asarray(raw[key])
    if value.shape != () or value.dtype.kind not in kinds:
        raise EnvelopeError(f"key {key!r} must be {expected}, got {value.tolist()!r} (shape {value.shape}, dtype "
                            f"{value.dtype})")
    return value.item()


def _names(raw: dict[str, Any], key: str, count: int, default_prefix: str) -> tuple[str, ...]:
    if key not in raw:
        return tuple(f"{default_prefix}{i}" for i in range(count))
    names = tuple(str(n) for n in np.atleast_1d(raw[key]).tolist())
    if len(names) != count:
        raise EnvelopeError(f"key {key!r} must hold {count} names, got {len(names)}")
    return names


def load_envelope(path: Path, *, ts: float = 900.0) -> Envelope:
    """Load an envelope ``.npz`` (format in the module docstring) as a discrete-time model at ``ts`` s in degC.

    Raises :class:`EnvelopeError` naming the key for a missing key, wrong shape, NaN, unstable ``A``, a unit other
    than C/K, or a sampling time that differs from ``ts``.
    """
    path = Path(path)
    raw = _read_npz(path)
    missing = [key for key in _REQUIRED_KEYS if key not in raw]
    if missing:
        raise EnvelopeError(f"envelope file {path.name!r} is missing keys {missing}; required: {list(_REQUIRED_KEYS)}")
    a, b, e, c = (_matrix(raw, key) for key in ("A", "B", "E", "C"))
    if a.ndim != 2 or a.shape[0] != a.shape[1]:
        raise EnvelopeError(f"key 'A' must be a square (nx, nx) matrix, got shape {a.shape}")
    nx = a.shape[0]
    if b.ndim != 2 or b.shape[0] != nx:
        raise EnvelopeError(f"key 'B' must have shape (nx, nz) with nx={nx}, got {b.shape}")
    if e.ndim != 2 or e.shape[0] != nx:
        raise EnvelopeError(f"key 'E' must have shape (nx, nd) with nx={nx}, got {e.shape}")
    nz, nd = b.shape[1], e.shape[1]
    if c.shape != (nz, nx):
        raise EnvelopeError(f"key 'C' must have shape (nz, nx) = ({nz}, {nx}), got {c.shape}")
    if nx == 0 or nz == 0 or nd == 0:
        raise EnvelopeError(f"keys 'A', 'B', 'E' must have at least one state, zone and disturbance, got nx={nx}, "
                            f"nz={nz}, nd={nd}")
    unit = str(_scalar(raw, "temperature_unit", "US", "'C' or 'K'"))
    if unit not in ("C", "K"):
        raise EnvelopeError(f"key 'temperature_unit' must be 'C' or 'K', got {unit!r}")
    continuous = _scalar(raw, "continuous", "biu", "a boolean scalar")
    if continuous not in (True, False, 0, 1):
        raise EnvelopeError(f"key 'continuous' must be a boolean scalar, got {continuous!r}")
    if bool(continuous):
        worst = float(np.max(np.linalg.eigvals(a).real))
        if worst >= 0.0:
            raise EnvelopeError(f"key 'A' must be stable (continuous time: all eigenvalues with real part < 0), "
                                f"got max real part {worst:.6g} 1/s")
        a, be = discretize(a, np.hstack([b, e]), ts=ts)
        b, e = be[:, :nz], be[:, nz:]
    else:
        if "ts" not in raw:
            raise EnvelopeError("key 'ts' is required when 'continuous' is false (the matrices' sampling time, s)")
        file_ts = float(_scalar(raw, "ts", "iuf", "a number of seconds"))
        if abs(file_ts - ts) > _TS_TOLERANCE_S:
            raise EnvelopeError(f"key 'ts' must equal the emulator's sampling time {ts} s, got {file_ts} s")
        radius = float(np.max(np.abs(np.linalg.eigvals(a))))
        if radius >= 1.0:
            raise EnvelopeError(f"key 'A' must be stable (discrete time: spectral radius < 1), got {radius:.6g}")
    ambient_index = int(_scalar(raw, "ambient_index", "iu", "an integer column index"))
    if not 0 <= ambient_index < nd:
        raise EnvelopeError(f"key 'ambient_index' must be in [0, {nd}), got {ambient_index}")
    q_max = _matrix(raw, "q_max")
    if q_max.shape != (nz,):
        raise EnvelopeError(f"key 'q_max' must have shape (nz,) = ({nz},), got {q_max.shape}")
    if "temperature_disturbances" in raw:
        given = np.asarray(raw["temperature_disturbances"])
        if given.ndim > 1 or given.dtype.kind not in "iu":
            raise EnvelopeError(f"key 'temperature_disturbances' must be integer column indices, got "
                                f"{given.tolist()!r} (dtype {given.dtype})")
        temps = tuple(int(i) for i in np.atleast_1d(given).tolist())
        if ambient_index not in temps:
            raise EnvelopeError(f"key 'temperature_disturbances' must include ambient_index={ambient_index}, "
                                f"got {list(temps)}")
    else:
        temps = (ambient_index,)
    if any(not 0 <= i < nd for i in temps):
        raise EnvelopeError(f"key 'temperature_disturbances' must hold indices in [0, {nd}), got {list(temps)}")
    offset = KELVIN_OFFSET if unit == "K" else 0.0
    if "x0" in raw:
        x0 = _matrix(raw, "x0")
        if x0.shape != (nx,):
            raise EnvelopeError(f"key 'x0' must have shape (nx,) = ({nx},), got {x0.shape}")
        x0 = x0 - offset
    else:
        x0 = np.full(nx, 20.0)
    if unit == "K":
        a = _balance_kelvin_rows(a, e, c, temps, name=path.name)
    return Envelope(
        A=a, B=b, E=e, C=c, ts=float(ts),
        zone_names=_names(raw, "zone_names", nz, "zone_"),
        disturbance_names=_names(raw, "disturbance_names", nd, "d_"),
        ambient_index=ambient_index, q_max=q_max, x0=x0,
        temperature_disturbances=temps, source_temperature_unit=unit,
    )


def _network_residual(a: np.ndarray, e: np.ndarray, temps: tuple[int, ...]) -> np.ndarray:
    """(nx,) row sums of (A - I) plus the temperature-valued columns of E (discrete A): 0 for a thermal network."""
    return (a - np.eye(a.shape[0])) @ np.ones(a.shape[0]) + e[:, list(temps)].sum(axis=1)


def _network_message(why: str, temps: tuple[int, ...], measure: str, worst: float, tolerance: float) -> str:
    return (f"{why}: rows of (A - I) plus the temperature-valued columns of E {list(temps)} must sum to 0 (with the "
            f"heating off the zones settle to the outdoor temperature), max {measure} is {worst:.3g}, expected <= "
            f"{tolerance:g}; list every temperature-valued disturbance column in key 'temperature_disturbances', "
            "and give 'continuous' as the matrices are (continuous ones labelled discrete fail this)")


def _check_offset_invariant(a: np.ndarray, e: np.ndarray, temps: tuple[int, ...], *, tolerance: float,
                            why: str = "an envelope must be a thermal network") -> None:
    """``(A - I) 1 + E[:, temps] 1 = 0``: with every temperature-valued disturbance at T and no heat, every state
    at T is steady (the house settles to the outdoor temperature); converting K -> degC is exact only then."""
    worst = float(np.max(np.abs(_network_residual(a, e, temps))))
    if worst > tolerance:
        raise EnvelopeError(_network_message(why, temps, "|row sum|", worst, tolerance))


def _balance_kelvin_rows(a: np.ndarray, e: np.ndarray, c: np.ndarray, temps: tuple[int, ...], *,
                         name: str) -> np.ndarray:
    """The discrete ``a`` of a file in K with its rows balanced exactly (module docstring).

    Refuses (:class:`EnvelopeError`) a row whose |row sum| exceeds ``_KELVIN_RELATIVE_TOLERANCE`` of the sum of the
    |entries| of (A - I) and E[:, temps] in that row; otherwise subtracts the residual from A's diagonal and, if the
    zone bias it would have caused after the K -> degC shift reaches ``_REPORTED_BIAS_K``, says so on stderr.
    """
    residual = _network_residual(a, e, temps)
    size = np.abs(a - np.eye(a.shape[0])).sum(axis=1) + np.abs(e[:, list(temps)]).sum(axis=1)
    relative = np.abs(residual) / np.maximum(size, np.finfo(float).tiny)
    worst = int(np.argmax(relative))
    if relative[worst] > _KELVIN_RELATIVE_TOLERANCE:
        raise EnvelopeError(_network_message(
            "temperature_unit 'K' can only be converted to degC for a thermal network", temps,
            f"|row sum| relative to the sum of |entries| of its row (row {worst}: {abs(residual[worst]):.3g} of "
            f"{size[worst]:.3g})", float(relative[worst]), _KELVIN_RELATIVE_TOLERANCE))
    bias = c @ np.linalg.solve(np.eye(a.shape[0]) - a, KELVIN_OFFSET * residual)  # (nz,) K, the shift's forcing
    if float(np.max(np.abs(bias))) >= _REPORTED_BIAS_K:
        sys.stderr.write(
            f"envelope {name}: rows of (A - I) plus the temperature columns of E balance to "
            f"{float(relative[worst]):.2g} of their size (max |row sum| {float(np.max(np.abs(residual))):.3g}); "
            f"after the K -> degC shift that residual would bias the zones' steady state by up to "
            f"{float(np.max(np.abs(bias))):.3g} K: removed it from A's diagonal\n")
    balanced = a.copy()
    balanced[np.diag_indices_from(balanced)] -= residual
    return balanced
