"""Headless matplotlib figures of results in the shared schema (labels from the schema)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import xarray as xr  # noqa: E402

from tz3d.results.io import atomic_write_bytes  # noqa: E402

SCALE = {"m": (1e3, "mm"), "N": (1e-3, "kN"), "N m": (1e-3, "kN m"), "m/s^2": (1.0, "m/s^2")}


def save_figure(fig, path: Path) -> Path:
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    plt.close(fig)
    return atomic_write_bytes(Path(path), buf.getvalue())


def label(var: xr.DataArray) -> tuple[float, str]:
    scale, unit = SCALE.get(var.attrs.get("units", ""), (1.0, var.attrs.get("units", "")))
    return scale, f"{var.name} [{unit}]"


def plot_time_histories(ds: xr.Dataset, path: Path, sleepers: Sequence[int] = (5, 11),
                        names: Sequence[str] = ("rail_bending_moment", "sleeper_displacement",
                                                "sleeper_ballast_force", "wheel_rail_force"),
                        title: str = "") -> Path:
    fig, axes = plt.subplots(len(names), 1, figsize=(8, 2.4 * len(names)), sharex=True)
    for ax, name in zip(np.atleast_1d(axes), names, strict=True):
        var = ds[name]
        scale, ylabel = label(var)
        if "sleeper" in var.dims:
            for s in sleepers:
                ax.plot(ds.time, var.sel(sleeper=s) * scale, label=f"sleeper {s}")
        else:
            for w in var.wheel.values:
                ax.plot(ds.time, var.sel(wheel=w) * scale, label=f"wheel {w}")
        ax.set_ylabel(ylabel, fontsize=8)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="upper right")
    np.atleast_1d(axes)[-1].set_xlabel("time [s]")
    if title:
        fig.suptitle(title)
    return save_figure(fig, path)


def plot_receptances(curves: Sequence[tuple[str, np.ndarray, np.ndarray]], path: Path, title: str = "") -> Path:
    """Receptance magnitudes on log axes; curves are (label, frequency, magnitude)."""
    fig, ax = plt.subplots(figsize=(7, 4))
    for name, f, mag in curves:
        ax.loglog(f, mag, label=name)
    ax.set_xlabel("frequency [Hz]")
    ax.set_ylabel("receptance_magnitude [m/N]")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    if title:
        ax.set_title(title)
    return save_figure(fig, path)


def plot_profile(x: np.ndarray, curves: Sequence[tuple[str, np.ndarray]], path: Path, ylabel: str,
                 title: str = "", xlabel: str = "sleeper") -> Path:
    fig, ax = plt.subplots(figsize=(8, 3.5))
    for name, y in curves:
        ax.plot(x, y, marker=".", label=name)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    if title:
        ax.set_title(title)
    return save_figure(fig, path)
