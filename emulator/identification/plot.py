"""PNG of an identification dataset: zone temperatures, supply temperature, mass flows, weather, mode."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import pandas as pd  # noqa: E402

__all__ = ["plot_dataset"]

_MODE_COLOURS = {0: "#dddddd", 2: "#ffe2c0"}  # off: grey, excitation: orange; thermostat unshaded


def _shade_modes(ax: plt.Axes, times: pd.Series, modes: pd.Series) -> None:
    change = modes.ne(modes.shift()).cumsum()
    for _, segment in modes.groupby(change):
        colour = _MODE_COLOURS.get(int(segment.iloc[0]))
        if colour is not None:
            ax.axvspan(times[segment.index[0]], times[segment.index[-1]], color=colour, lw=0, zorder=0)


def plot_dataset(frame: pd.DataFrame, path: Path, *, title: str = "") -> Path:
    """Write a four-panel PNG of the dataset ``frame`` (columns as written by ``emulator.identification.dataset``)
    to ``path``."""
    times = pd.to_datetime(frame["time"], utc=True)
    y = [c for c in frame.columns if c.startswith("y:")]
    u = [c for c in frame.columns if c.startswith("u:")]
    d = [c for c in frame.columns if c.startswith("d:")]
    fig, axes = plt.subplots(4, 1, figsize=(14, 11), sharex=True)
    panels = [(axes[0], y, "zone temperature [degC]"), (axes[1], u[:1], "supply temperature [degC]"),
              (axes[2], u[1:], "mass flow [kg/s]")]
    for ax, columns, label in panels:
        if "aux:mode[code]" in frame.columns:
            _shade_modes(ax, times, frame["aux:mode[code]"])
        for column in columns:
            ax.plot(times, frame[column], lw=0.6, label=column.split(":", 1)[1].split("[")[0])
        ax.set_ylabel(label)
        if len(columns) > 1:
            ax.legend(loc="upper right", ncol=len(columns), fontsize=7)
    ax = axes[3]
    ax.plot(times, frame[d[0]], lw=0.6, color="tab:blue")
    ax.set_ylabel(d[0].split(":", 1)[1])
    if len(d) > 1:
        twin = ax.twinx()
        twin.plot(times, frame[d[1]], lw=0.4, color="tab:orange", alpha=0.7)
        twin.set_ylabel(d[1].split(":", 1)[1])
    axes[0].set_title(title or "identification dataset (shaded: orange = excitation, grey = heating off)")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
