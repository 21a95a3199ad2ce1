"""Headless matplotlib figures of results in the shared schema (labels from the schema)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import xarray as xr

from tz3d.results.io import atomic_write_bytes

SCALE = {"m": (1e3, "mm"), "N": (1e-3, "kN"), "N m": (1e-3, "kN m"), "m/s^2": (1.0, "m/s^2")}


def pyplot():
    """matplotlib.pyplot on the headless Agg backend, imported with the first figure: a run
    that draws none does not pay its 0.6 s of import."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig, path: Path) -> Path:
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    pyplot().close(fig)
    return atomic_write_bytes(Path(path), buf.getvalue())


def words(name: str) -> str:
    """A schema name as an axis label: 'rail_bending_moment' -> 'Rail bending moment'."""
    text = str(name).replace("_", " ")
    return text[:1].upper() + text[1:]


def label(var: xr.DataArray) -> tuple[float, str]:
    """Display scale and axis label (words and unit) of a schema variable."""
    scale, unit = SCALE.get(var.attrs.get("units", ""), (1.0, var.attrs.get("units", "")))
    return scale, f"{words(var.name)} [{unit}]"


def readable_log_axes(ax, x: bool = True, y: bool = True) -> None:
    """Log axes with labelled ticks at 1-2-5 steps (a bare log axis labels one decade only)."""
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

    for on, axis, fmt in ((x, ax.xaxis, "{:g}"), (y, ax.yaxis, "{:.0e}")):
        if on:
            axis.set_major_locator(LogLocator(base=10, subs=(1.0, 2.0, 5.0), numticks=30))
            axis.set_major_formatter(FuncFormatter(lambda v, _pos, fmt=fmt: fmt.format(v)))
            axis.set_minor_formatter(NullFormatter())


def colours(n: int):
    """n distinguishable colours (tab20 beyond ten lines: no colour is reused under one legend)."""
    cmap = pyplot().get_cmap("tab10" if n <= 10 else "tab20")
    return [cmap(k % cmap.N) for k in range(n)]


def mark_transition(ax) -> None:
    """A line at x = 0 m, where the ballasted track meets the slab."""
    ax.axvline(0.0, color="k", lw=1.0, ls=":")
    ax.text(0.0, 0.97, " transition: slab | ballasted", transform=ax.get_xaxis_transform(), fontsize=7,
            va="top", ha="left")


def plot_time_histories(ds: xr.Dataset, path: Path, sleepers: Sequence[int] = (5, 11),
                        names: Sequence[str] = ("rail_bending_moment", "sleeper_displacement",
                                                "sleeper_ballast_force", "wheel_rail_force"),
                        title: str = "") -> Path:
    fig, axes = pyplot().subplots(len(names), 1, figsize=(8, 2.4 * len(names)), sharex=True)
    for ax, name in zip(np.atleast_1d(axes), names, strict=True):
        var = ds[name]
        scale, ylabel = label(var)
        if "sleeper" in var.dims:
            for s, c in zip(sleepers, colours(len(sleepers)), strict=True):
                ax.plot(ds.time, var.sel(sleeper=s) * scale, label=f"sleeper {s}", color=c)
        else:
            for w in var.wheel.values:
                ax.plot(ds.time, var.sel(wheel=w) * scale, label=f"wheel {w}")
        ax.set_ylabel(ylabel, fontsize=8)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="upper right")
    np.atleast_1d(axes)[-1].set_xlabel("Time [s]")
    if title:
        fig.suptitle(title)
    return save_figure(fig, path)


def plot_receptances(curves: Sequence[tuple[str, np.ndarray, np.ndarray]], path: Path, title: str = "") -> Path:
    """Receptance magnitudes on log axes; curves are (label, frequency, magnitude)."""
    fig, ax = pyplot().subplots(figsize=(7, 4))
    for name, f, mag in curves:
        ax.loglog(f, mag, label=name)
    ax.set_xlabel("Frequency [Hz]")
    ax.set_ylabel("Receptance magnitude [m/N]")
    readable_log_axes(ax)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    if title:
        ax.set_title(title)
    return save_figure(fig, path)


def plot_profile(x: np.ndarray, curves: Sequence[tuple[str, np.ndarray]], path: Path, ylabel: str,
                 title: str = "", xlabel: str = "x along the track [m]", transition: bool = True,
                 note: str = "", shade: tuple[float, float] | None = None) -> Path:
    """Curves over x (metres along the track by default, the transition marked) or another
    abscissa (``transition=False``); ``note`` is written on the plot and ``shade`` greys a range
    (e.g. an artefact and its cause)."""
    fig, ax = pyplot().subplots(figsize=(8, 3.5))
    if shade is not None:
        ax.axvspan(*shade, color="0.9", zorder=0)
    for (name, y), c in zip(curves, colours(len(curves)), strict=True):
        ax.plot(x, y, marker=".", label=name, color=c)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if transition:
        mark_transition(ax)
    if note:  # under the axis, clear of the data
        ax.text(0.0, -0.2, note, transform=ax.transAxes, fontsize=7, va="top", color="0.3")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    if title:
        ax.set_title(title)
    return save_figure(fig, path)
