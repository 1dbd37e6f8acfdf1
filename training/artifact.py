"""The SSM artifact: a versioned directory holding the identified model, its data and its metrics.

Layout (``FORMAT_VERSION`` 1, documented in docs/training.md)::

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
import platform
from collections.abc import Mapping
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import torch

from training.config import SysidConfig, config_from_mapping
from training.data import Dataset
from training.ssm import NeuralSSM

__all__ = ["FORMAT_VERSION", "ArtifactError", "SSMArtifact", "load_ssm", "save_ssm"]

FORMAT_VERSION = 1
WEIGHTS_FILE = "weights.pt"
CONFIG_FILE = "config.json"
METRICS_FILE = "metrics.json"
DATA_FILE = "data.npz"
PLOT_FILE = "prediction.png"


_LEGACY_SYSID = {"radiator_products": False, "input_linear_terms": True}
"""SysidConfig fields added after format version 1 first shipped, with the values older artifacts were built with."""


class ArtifactError(ValueError):
    """The artifact directory is missing a file, has another format version or fails its weights hash."""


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
        return config_from_mapping(SysidConfig, {**_LEGACY_SYSID, **self.config["sysid"]})


def save_ssm(directory: Path, *, model: NeuralSSM, config: SysidConfig, dataset: Dataset,
             metrics: Mapping[str, Any]) -> str:
    """Write weights, config.json, metrics.json and data.npz into ``directory``; returns the weights sha256."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    weights = directory / WEIGHTS_FILE
    torch.save({k: v.detach().clone() for k, v in model.state_dict().items()}, weights)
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
        "versions": {"torch": torch.__version__, "numpy": np.__version__, "python": platform.python_version()},
        "created": datetime.now(UTC).isoformat(timespec="seconds"),
    }
    (directory / CONFIG_FILE).write_text(json.dumps(description, indent=2) + "\n")
    (directory / METRICS_FILE).write_text(json.dumps(dict(metrics), indent=2) + "\n")
    _save_dataset(directory / DATA_FILE, dataset)
    return digest


def load_ssm(directory: Path) -> SSMArtifact:
    """Load an artifact written by :func:`save_ssm`; the model reproduces the saved predictions exactly.

    Raises :class:`ArtifactError` naming a missing file, an unsupported ``format_version`` or a hash mismatch.
    """
    directory = Path(directory)
    for name in (CONFIG_FILE, WEIGHTS_FILE, METRICS_FILE, DATA_FILE):
        if not (directory / name).is_file():
            raise ArtifactError(f"SSM artifact {directory}: missing {name}")
    config = json.loads((directory / CONFIG_FILE).read_text())
    if config.get("format_version") != FORMAT_VERSION:
        raise ArtifactError(f"SSM artifact {directory}: format_version is {config.get('format_version')!r}, "
                            f"expected {FORMAT_VERSION}")
    digest = _sha256(directory / WEIGHTS_FILE)
    if digest != config["weights_sha256"]:
        raise ArtifactError(f"SSM artifact {directory}: {WEIGHTS_FILE} sha256 is {digest}, config.json expects "
                            f"{config['weights_sha256']}")
    # artifacts written before the radiator features existed used plain products next to the scaled inputs
    sysid = config_from_mapping(SysidConfig, {**_LEGACY_SYSID, **config["sysid"]})
    model = NeuralSSM(ny=config["ny"], nu=config["nu"], nd=config["nd"], config=sysid)
    model.load_state_dict(torch.load(directory / WEIGHTS_FILE, weights_only=True))
    model.eval()
    model.requires_grad_(False)
    metrics = json.loads((directory / METRICS_FILE).read_text())
    return SSMArtifact(model=model, config=config, dataset=_load_dataset(directory / DATA_FILE), metrics=metrics,
                       sha256=digest)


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
        source=np.array(json.dumps(dataset.source)),
    )


def _load_dataset(path: Path) -> Dataset:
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
        )
