"""The SSM artifact: a versioned directory holding the identified model, its data and its metrics.

Layout (``FORMAT_VERSION`` 2, documented in docs/training.md)::

    weights.pt      state_dict of NeuralSSM (includes the normalisation buffers)
    config.json     format version, SysidConfig, dimensions, P, N, sampling time, column names/units, input limits,
                    normalisation, weights sha256, library versions
    metrics.json    evaluation (training/evaluation.py)
    data.npz        the identification Dataset (no pickles)
    prediction.png  predicted vs measured zone temperatures on the test split (written by the evaluation)
"""

from __future__ import annotations

import hashlib
import json
import os
import pickle
import platform
import shutil
import zipfile
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import torch

from training.config import SysidConfig, config_from_mapping
from training.data import Dataset
from training.ssm import NeuralSSM

__all__ = ["FORMAT_VERSION", "ArtifactError", "SSMArtifact", "check_target", "load_ssm", "save_ssm"]

FORMAT_VERSION = 2
"""2: the observer filters the past outputs, inputs and disturbances (1: an MLP over past outputs, not loadable)."""
WEIGHTS_FILE = "weights.pt"
CONFIG_FILE = "config.json"
METRICS_FILE = "metrics.json"
DATA_FILE = "data.npz"
PLOT_FILE = "prediction.png"




class ArtifactError(ValueError):
    """The artifact directory is missing a file, holds a file that is unreadable or does not belong with the others
    (another format version, a failed hash, another dataset's dimensions or sampling time); the message names it."""


@dataclass(frozen=True)
class SSMArtifact:
    """A loaded SSM artifact."""

    model: NeuralSSM
    """The model in eval mode, parameters frozen (requires_grad False)."""
    config: dict[str, Any]
    """Contents of config.json (see module docstring)."""
    dataset: Dataset
    """The identification data (train/dev/test split included)."""
    metrics: dict[str, Any]
    """Contents of metrics.json."""
    sha256: str
    """sha256 hex digest of weights.pt."""

    @property
    def sysid_config(self) -> SysidConfig:
        """The SysidConfig the model was built and trained with."""
        return config_from_mapping(SysidConfig, self.config["sysid"])


ARTIFACT_FILES = frozenset({WEIGHTS_FILE, CONFIG_FILE, METRICS_FILE, DATA_FILE, PLOT_FILE})


def check_target(directory: Path) -> None:
    """Raise :class:`ArtifactError` unless ``directory`` may be written as an artifact: new, empty, or an earlier
    artifact (only its files): :func:`save_ssm` replaces the whole directory, so anything else in it would be lost."""
    directory = Path(directory)
    if not directory.exists():
        if directory.resolve().name == "":
            raise ArtifactError(f"SSM artifact {directory}: expected a directory that can be named, got the root")
        return
    if not directory.is_dir():
        raise ArtifactError(f"SSM artifact {directory}: exists and is not a directory")
    foreign = sorted(p.name for p in directory.iterdir() if p.name not in ARTIFACT_FILES)
    if foreign:
        raise ArtifactError(f"SSM artifact {directory}: holds other files {foreign[:5]}, which writing the artifact "
                            f"would delete; expected a new or empty directory, or an earlier SSM artifact")


def save_ssm(directory: Path, *, model: NeuralSSM, config: SysidConfig, dataset: Dataset,
             metrics: Mapping[str, Any], plot: Callable[[Path], None] | None = None) -> str:
    """Write weights, config.json, metrics.json and data.npz (and, by ``plot(path)``, prediction.png) as the
    artifact ``directory``; returns the weights sha256.

    All files are written into a staging directory beside ``directory`` and moved into place together at the end,
    so an interrupted or failing save leaves an existing artifact as it was, never a mix of old and new files.
    """
    directory = Path(directory).resolve()  # "." has no name to stage beside
    check_target(directory)
    directory.parent.mkdir(parents=True, exist_ok=True)
    staging = directory.with_name(f".{directory.name}.partial")
    shutil.rmtree(staging, ignore_errors=True)
    staging.mkdir()
    try:
        digest = _write_files(staging, model=model, config=config, dataset=dataset, metrics=metrics)
        if plot is not None:
            plot(staging / PLOT_FILE)
        _replace_directory(staging, directory)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return digest


def _write_files(directory: Path, *, model: NeuralSSM, config: SysidConfig, dataset: Dataset,
                 metrics: Mapping[str, Any]) -> str:
    weights = directory / WEIGHTS_FILE
    torch.save({k: v.detach().clone() for k, v in model.state_dict().items()}, weights)
    _save_dataset(directory / DATA_FILE, dataset)
    digest = _sha256(weights)
    description = {
        "format_version": FORMAT_VERSION,
        "kind": "neural_ssm",
        "sysid": config.to_dict(),
        "ny": model.ny, "nu": model.nu, "nd": model.nd, "nx": model.nx,
        "past_window": model.past_window, "horizon": model.horizon,
        "parameter_count": model.parameter_count(),
        "sampling_time_s": dataset.sampling_time_s,
        "output_names": list(dataset.output_names), "output_units": list(dataset.output_units),
        "input_names": list(dataset.input_names), "input_units": list(dataset.input_units),
        "disturbance_names": list(dataset.disturbance_names),
        "disturbance_units": list(dataset.disturbance_units),
        "input_min": dataset.input_min.tolist(), "input_max": dataset.input_max.tolist(),
        "normalization": {name: getattr(model, name).tolist() for name in
                          ("y_mean", "y_scale", "u_mean", "u_scale", "d_mean", "d_scale")},
        "weights_file": WEIGHTS_FILE,
        "weights_sha256": digest,
        "data_sha256": _sha256(directory / DATA_FILE),
        "versions": {"torch": torch.__version__, "numpy": np.__version__, "python": platform.python_version()},
        "created": datetime.now(UTC).isoformat(timespec="seconds"),
    }
    (directory / METRICS_FILE).write_text(json.dumps(_json_ready(metrics), indent=2, allow_nan=False) + "\n")
    (directory / CONFIG_FILE).write_text(json.dumps(description, indent=2) + "\n")
    return digest


def _json_ready(value: Any) -> Any:
    """``value`` with every non-finite float as None (JSON has no NaN or infinity; a metric that is not finite is
    reported as null rather than lose the model)."""
    if isinstance(value, float):
        return value if np.isfinite(value) else None
    if isinstance(value, Mapping):
        return {key: _json_ready(item) for key, item in value.items()}
    if isinstance(value, list | tuple):
        return [_json_ready(item) for item in value]
    return value


def _replace_directory(new: Path, target: Path) -> None:
    """Move the finished directory ``new`` onto ``target`` (two renames; the old artifact is removed only once the
    new one is in place)."""
    if not target.exists():
        os.replace(new, target)
        return
    old = target.with_name(f".{target.name}.old")
    shutil.rmtree(old, ignore_errors=True)
    os.replace(target, old)
    os.replace(new, target)
    shutil.rmtree(old, ignore_errors=True)


def load_ssm(directory: Path) -> SSMArtifact:
    """Load an artifact written by :func:`save_ssm`; the model reproduces the saved predictions exactly.

    Raises :class:`ArtifactError` naming a missing or unreadable file, an unsupported ``format_version``, a hash
    mismatch, or files that do not belong together (the dataset's dimensions, names, units, limits or sampling time
    other than config.json's; weights of another shape).
    """
    directory = Path(directory)
    for name in (CONFIG_FILE, WEIGHTS_FILE, METRICS_FILE, DATA_FILE):
        if not (directory / name).is_file():
            raise ArtifactError(f"SSM artifact {directory}: missing {name}")
    config = _read_json(directory, CONFIG_FILE)
    if config.get("format_version") != FORMAT_VERSION:
        raise ArtifactError(f"SSM artifact {directory}: format_version is {config.get('format_version')!r}, "
                            f"expected {FORMAT_VERSION} (version 1 observed past outputs only; identify again with "
                            f"python -m training sysid)")
    missing = sorted({"sysid", "ny", "nu", "nd", "weights_sha256", "sampling_time_s"} - set(config))
    if missing:
        raise ArtifactError(f"SSM artifact {directory}: {CONFIG_FILE} lacks {missing}")
    digest = _sha256(directory / WEIGHTS_FILE)
    if digest != config["weights_sha256"]:
        raise ArtifactError(f"SSM artifact {directory}: {WEIGHTS_FILE} sha256 is {digest}, config.json expects "
                            f"{config['weights_sha256']}")
    if "data_sha256" in config and _sha256(directory / DATA_FILE) != config["data_sha256"]:  # absent before 2026-12-14
        raise ArtifactError(f"SSM artifact {directory}: {DATA_FILE} is not the dataset these weights were "
                            f"identified from (its sha256 differs from config.json's data_sha256)")
    try:
        # a field since removed from SysidConfig is accepted at the value the code now always behaves as
        sysid = config_from_mapping(SysidConfig, config["sysid"])
        model = NeuralSSM(ny=config["ny"], nu=config["nu"], nd=config["nd"], config=sysid)
    except (ValueError, TypeError) as error:
        raise ArtifactError(f"SSM artifact {directory}: {CONFIG_FILE} does not describe a model: {error}") from None
    try:
        model.load_state_dict(torch.load(directory / WEIGHTS_FILE, weights_only=True))
    except (RuntimeError, EOFError, pickle.UnpicklingError) as error:  # not this model's state dict
        raise ArtifactError(f"SSM artifact {directory}: {WEIGHTS_FILE} does not fit {CONFIG_FILE}: "
                            f"{str(error).splitlines()[0][:300]}") from None
    model.eval()
    model.requires_grad_(False)
    metrics = _read_json(directory, METRICS_FILE)
    dataset = _load_dataset(directory / DATA_FILE)
    _check_dataset_fits(directory, config, dataset)
    return SSMArtifact(model=model, config=config, dataset=dataset, metrics=metrics, sha256=digest)


def _read_json(directory: Path, name: str) -> dict[str, Any]:
    try:
        value = json.loads((directory / name).read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise ArtifactError(f"SSM artifact {directory}: {name} is not readable JSON ({error})") from None
    if not isinstance(value, dict):
        raise ArtifactError(f"SSM artifact {directory}: {name} must hold a JSON object, got {type(value).__name__}")
    return value


def _check_dataset_fits(directory: Path, config: Mapping[str, Any], dataset: Dataset) -> None:
    """Raise :class:`ArtifactError` if data.npz is not the dataset config.json describes."""
    expected: dict[str, Any] = {
        "ny": config["ny"], "nu": config["nu"], "nd": config["nd"], "sampling_time_s": config["sampling_time_s"],
        **{key: config[key] for key in ("output_names", "output_units", "input_names", "input_units",
                                        "disturbance_names", "disturbance_units", "input_min", "input_max")
           if key in config},
    }
    for key, value in expected.items():
        got = getattr(dataset, key)
        got = got.tolist() if isinstance(got, np.ndarray) else list(got) if isinstance(got, tuple) else got
        if got != value:
            raise ArtifactError(f"SSM artifact {directory}: {DATA_FILE} has {key} {got!r}, {CONFIG_FILE} {value!r}; "
                                f"expected the dataset the model was identified from")


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _save_dataset(path: Path, dataset: Dataset) -> None:
    np.savez_compressed(
        path,
        times=dataset.times.astype("datetime64[s]").astype(np.int64),
        y=dataset.y, u=dataset.u, d=dataset.d,
        output_names=np.array(dataset.output_names), output_units=np.array(dataset.output_units),
        input_names=np.array(dataset.input_names), input_units=np.array(dataset.input_units),
        disturbance_names=np.array(dataset.disturbance_names),
        disturbance_units=np.array(dataset.disturbance_units),
        input_min=dataset.input_min, input_max=dataset.input_max,
        sampling_time_s=np.array(dataset.sampling_time_s),
        split_names=np.array(list(dataset.split)), split=np.array(list(dataset.split.values()), dtype=np.int64),
        source=np.array(json.dumps(dataset.source)), utc_offset_h=np.array(dataset.utc_offset_h),
    )


def _load_dataset(path: Path) -> Dataset:
    try:
        return _read_dataset(path)
    except (OSError, ValueError, KeyError, zipfile.BadZipFile) as error:  # numpy's errors for a foreign file
        raise ArtifactError(f"SSM artifact {path.parent}: {path.name} is not a readable dataset archive "
                            f"({type(error).__name__}: {str(error)[:200]})") from None


def _read_dataset(path: Path) -> Dataset:
    with np.load(path, allow_pickle=False) as z:
        names = lambda key: tuple(str(s) for s in z[key])  # noqa: E731
        return Dataset(
            times=z["times"].astype("datetime64[s]"), y=z["y"], u=z["u"], d=z["d"],
            output_names=names("output_names"), output_units=names("output_units"),
            input_names=names("input_names"), input_units=names("input_units"),
            disturbance_names=names("disturbance_names"), disturbance_units=names("disturbance_units"),
            input_min=z["input_min"], input_max=z["input_max"], sampling_time_s=float(z["sampling_time_s"]),
            split={str(k): (int(a), int(b)) for k, (a, b) in zip(z["split_names"], z["split"], strict=True)},
            source=json.loads(str(z["source"])),
            utc_offset_h=float(z["utc_offset_h"]) if "utc_offset_h" in z.files else 0.0,  # absent before 2026-12-14
        )
