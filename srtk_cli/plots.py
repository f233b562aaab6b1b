"""Figures of a run log: joint tracking and loop timing.

Each figure function takes a run log (an open `h5py.File`/group, or a path, opened read-only
in SWMR mode so a log still being written can be drawn) and an optional empty matplotlib
`Figure` to draw into, and returns the Figure. Nothing here imports pyplot or shows a window:
save with `save` (PNG, PDF or SVG by the file's extension) or display the Figure yourself.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import h5py
import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.ticker import FuncFormatter, LogLocator

from srtk_cli import logger

LogSource = h5py.Group | str | os.PathLike[str]

DPI = 150
TRACKING_SIZE = (12.0, 10.0)  # inches: 1800 x 1500 pixels at DPI
TIMING_SIZE = (12.0, 5.0)  # 1800 x 750
FORMATS = {".png": "png", ".pdf": "pdf", ".svg": "svg"}
_BINS = 60


@contextmanager
def open_log(source: LogSource) -> Iterator[h5py.Group]:
    """The log's root group: `source` itself if already open, else the file opened with
    `srtk_cli.logger.open_log` (SWMR-read, so a run still writing it goes on) and closed on
    exit. A file that cannot be read raises ValueError with a one-line reason."""
    if isinstance(source, h5py.Group):
        yield source
        return
    path = Path(source)
    if not path.is_file():
        raise ValueError(f"{path}: no such file" if not path.exists() else f"{path}: not a file")
    if not h5py.is_hdf5(path):
        raise ValueError(f"{path}: not an HDF5 file (is it an srtk run log?)")
    try:
        f = logger.open_log(path)
    except OSError as exc:
        raise ValueError(f"{path}: cannot open the log: {exc}") from exc
    with f:
        yield f


def _read(log: h5py.Group, specs: dict[str, tuple[int, ...]]) -> dict[str, np.ndarray]:
    """Datasets named in `specs` (name -> shape of one row), cut to their common length."""
    where = log.file.filename
    datasets = {}
    for name, row in specs.items():
        ds = log.get(name)
        if not isinstance(ds, h5py.Dataset):
            raise ValueError(f"{where}: no dataset {name!r}; is it an srtk run log?")
        if ds.ndim == 0 or ds.shape[1:] != row:
            expected = "(N, " + ", ".join(map(str, row)) + ")" if row else "(N,)"
            raise ValueError(f"{where}: dataset {name!r} has shape {ds.shape}, expected {expected}")
        datasets[name] = ds
    # A log being written grows dataset by dataset: use the rows that all of them have.
    n = min(ds.shape[0] for ds in datasets.values())
    if n == 0:
        raise ValueError(f"{where}: the log has no cycles recorded yet")
    return {name: ds[:n] for name, ds in datasets.items()}


def _attr(log: h5py.Group, name: str, default: str = "?") -> str:
    value = log.attrs.get(name, default)
    if isinstance(value, bytes):
        value = value.decode("utf-8", "replace")
    return str(value)


def _run_line(log: h5py.Group) -> str:
    """'mode M · backend B · run R · start' from the root attributes."""
    parts = [
        f"mode {_attr(log, 'mode')}",
        f"backend {_attr(log, 'backend')}",
        f"run {_attr(log, 'run_id')}",
        _attr(log, "start_utc", ""),
    ]
    return " · ".join(p for p in parts if p)


def _new_figure(fig: Figure | None, size: tuple[float, float]) -> Figure:
    if fig is None:
        return Figure(figsize=size, dpi=DPI, layout="constrained")
    if fig.axes:
        raise ValueError("draw into an empty Figure")
    return fig


def tracking_figure(source: LogSource, fig: Figure | None = None) -> Figure:
    """Measured and desired joint angles against time, and the error q_des - q, in degrees.

    One panel pair per joint: joints 1-3 (the arm) on the left, 4-6 (the wrist) on the right;
    the angle on top, the error below. Desired values are drawn where they are finite (a
    NaN leaves a gap); a joint without any says "no desired trajectory" (zero-g mode).
    Axes carry gids "q1".."q6" and "e1".."e6", lines the labels "measured", "desired", "error".
    """
    with open_log(source) as log:
        d = _read(log, {"t": (), "q": (6,), "q_des": (6,)})
        command, run = _attr(log, "command"), _run_line(log)
    t, q, q_des = d["t"], np.degrees(d["q"]), np.degrees(d["q_des"])
    fig = _new_figure(fig, TRACKING_SIZE)
    axes = fig.subplots(6, 2, sharex=True, height_ratios=[2.5, 1] * 3)
    any_desired = False
    for j in range(6):
        ax, ax_err = axes[2 * (j % 3), j // 3], axes[2 * (j % 3) + 1, j // 3]
        ax.set_gid(f"q{j + 1}")
        ax_err.set_gid(f"e{j + 1}")
        ax.plot(t, q[:, j], color="C0", lw=1.2, label="measured")
        if np.isfinite(q_des[:, j]).any():
            any_desired = True
            ax.plot(t, q_des[:, j], color="C1", lw=1.2, ls="--", label="desired")
            ax_err.plot(t, q_des[:, j] - q[:, j], color="C3", lw=1.0, label="error")
            ax_err.axhline(0.0, color="0.6", lw=0.6, zorder=0)
        else:
            ax_err.text(
                0.5, 0.5, "no desired trajectory", transform=ax_err.transAxes,
                ha="center", va="center", color="0.4",
            )  # fmt: skip
            ax_err.set_yticks([])
        ax.set_ylabel(f"q{j + 1} (deg)")
        ax_err.set_ylabel("error (deg)")
        for a in (ax, ax_err):
            a.grid(True, lw=0.4, alpha=0.5)
    for col in range(2):
        axes[-1, col].set_xlabel("t (s)")
    handles = [
        *axes[0, 0].get_lines(),
        *(line for line in axes[1, 0].get_lines() if line.get_label() == "error"),
    ]
    labels = {
        "measured": "measured $q$",
        "desired": r"desired $q_\mathrm{des}$",
        "error": r"error $q_\mathrm{des} - q$",
    }
    fig.legend(
        handles, [labels[h.get_label()] for h in handles], loc="outside upper right", ncols=3
    )
    note = "" if any_desired else " (no desired trajectory)"
    fig.suptitle(f"Joint tracking: {command}{note}\n{run}", x=0.02, ha="left")
    return fig


def _percentile_lines(ax: Axes, values_us: np.ndarray) -> None:
    """Vertical lines at p50, p99 and max, labelled with their values."""
    marks = [
        ("p50", np.percentile(values_us, 50), "C1", "--"),
        ("p99", np.percentile(values_us, 99), "C3", "-."),
        ("max", np.max(values_us), "k", ":"),
    ]
    for name, value, color, style in marks:
        ax.axvline(value, color=color, ls=style, lw=1.5, label=f"{name} {_us(value)}")


def _us(value: float) -> str:
    return f"{value:,.0f} µs" if abs(value) >= 100 else f"{value:.3g} µs"


def _histogram(ax: Axes, values_us: np.ndarray) -> None:
    """Counts in log-spaced bins (timing has a heavy tail: host stalls of tens of ms); values
    at or below the first edge (1 ns at least) count in the first bin, so the bars sum to N."""
    lo = max(float(values_us.min()), 1e-3)
    hi = max(float(values_us.max()), lo * 1.01)
    edges = np.geomspace(lo, hi, _BINS + 1)
    ax.hist(np.clip(values_us, lo, hi), bins=edges, color="C0", alpha=0.75, log=True)
    ax.set_xscale("log")
    subs = (1.0, 2.0, 5.0) if hi / lo < 300 else (1.0,)  # 1-2-5 ticks unless they would crowd
    ax.xaxis.set_major_locator(LogLocator(subs=subs))
    ax.xaxis.set_major_formatter(FuncFormatter(lambda x, _: f"{x:,.0f}" if x >= 1 else f"{x:g}"))
    ax.set_ylabel("cycles")
    ax.grid(True, which="major", lw=0.4, alpha=0.5)


def timing_figure(source: LogSource, fig: Figure | None = None) -> Figure:
    """Histograms of each cycle's lateness and compute time (us), p50/p99/max marked.

    The title gives the overrun count (cycles flagged `overrun`) and missed deadlines.
    """
    with open_log(source) as log:
        d = _read(log, {"late_ns": (), "compute_ns": (), "overrun": ()})
        missed = int(np.sum(log["missed"][: len(d["overrun"])])) if "missed" in log else None
        command, run = _attr(log, "command"), _run_line(log)
        rate_hz = _rate(log)
    late_us, compute_us = d["late_ns"] / 1e3, d["compute_ns"] / 1e3
    n, overruns = len(late_us), int(np.count_nonzero(d["overrun"]))
    fig = _new_figure(fig, TIMING_SIZE)
    ax_late, ax_compute = fig.subplots(1, 2)
    for ax, values, title, xlabel in (
        (ax_late, late_us, "Cycle start lateness", "lateness after the deadline (µs)"),
        (ax_compute, compute_us, "Compute time per cycle", "compute time (µs)"),
    ):
        _histogram(ax, values)
        _percentile_lines(ax, values)
        ax.set_title(title)
        ax.set_xlabel(xlabel)
    ax_late.set_gid("lateness")
    ax_compute.set_gid("compute")
    if rate_hz:
        ax_compute.axvline(1e6 / rate_hz, color="0.5", lw=1.0, label=f"period {_us(1e6 / rate_hz)}")
    for ax in (ax_late, ax_compute):
        ax.legend(loc="upper right", fontsize="small")
    counts = f"{overruns:,} overruns in {n:,} cycles ({100 * overruns / n:.2f} %)"
    if missed is not None:
        counts += f", {missed:,} missed deadlines"
    fig.suptitle(f"Loop timing: {counts}\n{command} · {run}", x=0.02, ha="left")
    return fig


def _rate(log: h5py.Group) -> float | None:
    """The loop rate in Hz from the `rate_hz` attribute, if it holds a positive number."""
    try:
        rate = float(log.attrs.get("rate_hz", "nan"))
    except (TypeError, ValueError):
        return None
    return rate if rate > 0 else None


FIGURES: dict[str, Callable[..., Figure]] = {"tracking": tracking_figure, "timing": timing_figure}


def output_format(path: str | os.PathLike[str]) -> str:
    """The file format for `path` from its extension: png, pdf or svg, else ValueError."""
    suffix = Path(path).suffix.lower()
    if suffix not in FORMATS:
        raise ValueError(
            f"{path}: unknown figure format {repr(suffix) if suffix else '(no extension)'}; "
            f"use one of {', '.join(FORMATS)}"
        )
    return FORMATS[suffix]


def save(fig: Figure, path: str | os.PathLike[str]) -> Path:
    """Write `fig` to `path` (PNG, PDF or SVG by the extension) at `DPI`; returns the path."""
    fmt = output_format(path)
    path = Path(path)
    fig.savefig(path, format=fmt, dpi=DPI)
    return path
