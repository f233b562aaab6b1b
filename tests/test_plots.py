"""`srtk plot` and its figures, on real HDF5 logs written here to the run-log schema."""

from __future__ import annotations

import json
import os
import struct
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
from click.testing import CliRunner
from matplotlib.figure import Figure

from srtk_cli import plots
from srtk_cli.cli import main

REPO = Path(__file__).resolve().parents[1]
N = 3000  # cycles: 3 s at 1 kHz
EVENT = np.dtype(
    [
        ("t", "f8"),
        ("wall_utc", h5py.string_dtype()),
        ("code", "i8"),
        ("severity", "i8"),
        ("joint", "i8"),
        ("message", h5py.string_dtype()),
    ]
)


def synthetic_run(zero_g: bool = False) -> dict[str, np.ndarray]:
    """Known data: a sine per joint followed with a small lag, and heavy-tailed timing."""
    rng = np.random.default_rng(3)
    t = np.arange(N) * 1e-3
    j = np.arange(1, 7)
    q_des = np.radians(20.0 * j) * np.sin(2 * np.pi * 0.5 * t[:, None] + j)
    q = np.radians(20.0 * j) * np.sin(2 * np.pi * 0.5 * (t[:, None] - 0.01) + j)
    late_ns = rng.lognormal(np.log(15e3), 0.5, N).astype(np.int64)
    late_ns[::500] = 40_000_000  # host stalls of 40 ms
    compute_ns = rng.lognormal(np.log(80e3), 0.3, N).astype(np.int64)
    overrun = late_ns > 1_000_000
    missed = np.where(overrun, late_ns // 1_000_000, 0)
    if zero_g:
        q_des[:] = np.nan
    nan3 = np.full((N, 3), np.nan)
    return {
        "t": t,
        "q": q,
        "qd": np.gradient(q, t, axis=0),
        "q_des": q_des,
        "qd_des": np.gradient(q_des, t, axis=0),
        "qdd_des": np.zeros((N, 6)),
        "tau_cmd": np.zeros((N, 6)),
        "tau": np.zeros((N, 6)),
        "x": nan3,
        "x_des": nan3,
        "f_ext": nan3,
        "late_ns": late_ns,
        "compute_ns": compute_ns,
        "overrun": overrun,
        "missed": missed,
        "power": np.ones(N, bool),
        "brakes": np.zeros(N, bool),
        "calibrated": np.ones(N, bool),
        "faults": np.zeros(N, np.int64),
        "sim/q": q,
        "sim/qd": np.gradient(q, t, axis=0),
    }


def write_log(path: Path, data: dict[str, np.ndarray], mode: str = "joint") -> Path:
    """An HDF5 run log following the schema (datasets, events, root attributes)."""
    with h5py.File(path, "w", libver="latest") as f:
        for name, value in data.items():
            f.create_dataset(name, data=value, maxshape=(None, *value.shape[1:]), chunks=True)
        f.create_dataset("events", shape=(0,), maxshape=(None,), dtype=EVENT, chunks=True)
        f.attrs.update(
            srtk_version="0.1.0",
            command="move-joint 10 20 30 40 50 60 --ms 0.05" if mode == "joint" else "zero-g",
            mode=mode,
            backend="sim",
            rate_hz=1000.0,
            start_utc="2025-01-01T12:00:00Z",
            gains=json.dumps({"kp": [100.0] * 6, "kd": [10.0] * 6}),
            calibration=json.dumps({}),
            run_id="20250101-120000-1",
        )
    return path


@pytest.fixture
def run_log(tmp_path: Path) -> tuple[Path, dict[str, np.ndarray]]:
    data = synthetic_run()
    return write_log(tmp_path / "run.h5", data), data


def axes_by_gid(fig: Figure) -> dict[str, object]:
    return {ax.get_gid(): ax for ax in fig.axes if ax.get_gid()}


def line(ax, label: str):
    (found,) = [ln for ln in ax.get_lines() if ln.get_label() == label]
    return found


def png_size(path: Path) -> tuple[int, int]:
    head = path.read_bytes()[:24]
    assert head[:8] == b"\x89PNG\r\n\x1a\n" and head[12:16] == b"IHDR"
    return struct.unpack(">II", head[16:24])


def run_cli(*args: str) -> subprocess.CompletedProcess[str]:
    """`plot` in a fresh headless interpreter (no display, a GUI backend asked for)."""
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    env.update(PYTHONPATH=str(REPO), MPLBACKEND="tkagg")
    return subprocess.run(
        [sys.executable, "-m", "srtk_cli.cli", "plot", *args],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )


def invoke(*args: str):
    """`srtk plot ARGS` in this process, through the real command group."""
    return CliRunner().invoke(main, ["plot", *args])


def test_tracking_lines_are_the_logged_data_in_degrees(run_log) -> None:
    path, data = run_log
    fig = plots.tracking_figure(path)
    axes = axes_by_gid(fig)
    for j in range(6):
        ax, ax_err = axes[f"q{j + 1}"], axes[f"e{j + 1}"]
        measured, desired, error = line(ax, "measured"), line(ax, "desired"), line(ax_err, "error")
        for ln in (measured, desired, error):
            np.testing.assert_array_equal(ln.get_xdata(), data["t"])
        np.testing.assert_allclose(measured.get_ydata(), data["q"][:, j] * 180 / np.pi, atol=1e-12)
        np.testing.assert_allclose(
            desired.get_ydata(), data["q_des"][:, j] * 180 / np.pi, atol=1e-12
        )
        np.testing.assert_allclose(
            error.get_ydata(), (data["q_des"][:, j] - data["q"][:, j]) * 180 / np.pi, atol=1e-12
        )
        assert "deg" in ax.get_ylabel() and "deg" in ax_err.get_ylabel()
    title = fig.get_suptitle()
    assert "move-joint 10 20 30 40 50 60 --ms 0.05" in title and "mode joint" in title
    assert "no desired trajectory" not in title


def test_tracking_of_a_zero_g_run(tmp_path: Path) -> None:
    data = synthetic_run(zero_g=True)
    fig = plots.tracking_figure(write_log(tmp_path / "zg.h5", data, mode="zero-g"))
    axes = axes_by_gid(fig)
    for j in range(6):
        labels = [ln.get_label() for ln in axes[f"q{j + 1}"].get_lines()]
        assert labels == ["measured"]
        texts = [t.get_text() for t in axes[f"e{j + 1}"].texts]
        assert texts == ["no desired trajectory"]
    assert "no desired trajectory" in fig.get_suptitle() and "mode zero-g" in fig.get_suptitle()


def test_tracking_with_partly_missing_desired(tmp_path: Path) -> None:
    data = synthetic_run()
    data["q_des"][1000:2000] = np.nan  # e.g. a zero-g stretch: a gap, not a straight line
    fig = plots.tracking_figure(write_log(tmp_path / "gap.h5", data))
    desired = line(axes_by_gid(fig)["q2"], "desired")
    y = np.asarray(desired.get_ydata())
    assert np.isnan(y[1000:2000]).all()
    np.testing.assert_allclose(y[:1000], np.degrees(data["q_des"][:1000, 1]), atol=1e-12)


def test_timing_histograms_and_percentiles(run_log) -> None:
    path, data = run_log
    fig = plots.timing_figure(path)
    axes = axes_by_gid(fig)
    for gid, name in (("lateness", "late_ns"), ("compute", "compute_ns")):
        ax = axes[gid]
        assert sum(p.get_height() for p in ax.patches) == N
        values_us = data[name] / 1000.0
        expected = {
            "p50": np.percentile(values_us, 50),
            "p99": np.percentile(values_us, 99),
            "max": values_us.max(),
        }
        for label, value in expected.items():
            (mark,) = [ln for ln in ax.get_lines() if ln.get_label().startswith(label + " ")]
            np.testing.assert_allclose(mark.get_xdata(), [value, value], rtol=1e-12)
            assert "µs" in mark.get_label()
        assert "µs" in ax.get_xlabel()
    assert any(ln.get_label().startswith("period 1,000 µs") for ln in axes["compute"].get_lines())
    overruns = int(np.count_nonzero(data["overrun"]))
    assert overruns == 6
    title = fig.get_suptitle()
    assert f"{overruns} overruns in 3,000 cycles" in title
    assert f"{int(data['missed'].sum())} missed deadlines" in title


def test_a_log_growing_dataset_by_dataset_uses_the_common_rows(tmp_path: Path) -> None:
    data = synthetic_run()
    path = write_log(tmp_path / "partial.h5", data)
    with h5py.File(path, "a") as f:
        f["q_des"].resize((N - 7, 6))  # the writer has not reached q_des yet for 7 rows
    fig = plots.tracking_figure(path)
    measured = line(axes_by_gid(fig)["q1"], "measured")
    assert len(measured.get_xdata()) == N - 7


def test_figures_accept_an_open_file_and_a_figure(run_log) -> None:
    path, _ = run_log
    with h5py.File(path, "r") as f:
        mine = Figure()
        assert plots.timing_figure(f, fig=mine) is mine
        with pytest.raises(ValueError, match="empty Figure"):
            plots.tracking_figure(f, fig=mine)


def test_cli_png_beside_the_log(run_log) -> None:
    path, _ = run_log
    out = run_cli(str(path))
    assert out.returncode == 0, out.stderr
    tracking, timing = path.with_name("run-tracking.png"), path.with_name("run-timing.png")
    assert out.stdout.split() == [str(tracking), str(timing)]
    assert png_size(tracking) == (1800, 1500)  # 12 x 10 in at 150 dpi
    assert png_size(timing) == (1800, 750)  # 12 x 5 in at 150 dpi


def test_cli_output_formats(run_log, tmp_path: Path) -> None:
    path, _ = run_log
    magic = {".pdf": b"%PDF-", ".svg": b"<?xml", ".png": b"\x89PNG"}
    for ext, head in magic.items():
        target = tmp_path / f"fig{ext}"
        result = invoke(str(path), "-o", str(target), "--figure", "timing")
        assert result.exit_code == 0, result.output
        assert result.output.strip() == str(target)
        assert target.read_bytes().startswith(head)
    assert b"<svg" in (tmp_path / "fig.svg").read_bytes()[:1000]
    result = invoke(str(path), "-o", str(tmp_path / "both.pdf"))
    assert result.exit_code == 0, result.output
    for name in ("tracking", "timing"):
        assert (tmp_path / f"both-{name}.pdf").read_bytes().startswith(b"%PDF-")


LIVE_WRITER = """
import sys
import numpy as np
from srtk_cli.logger import COLUMNS, RunLogger

fields = [(c.field, c.dtype, (c.width,) if c.width else ()) for c in COLUMNS]
dtype = np.dtype([("run_id", "i8"), *fields])

def rows(k0, n):
    rec = np.zeros(n, dtype)
    rec["run_id"] = 1
    rec["t"] = (k0 + np.arange(n)) * 1e-3
    rec["q"] = np.sin(rec["t"])[:, None] * np.arange(1, 7)
    rec["q_des"] = np.nan
    rec["late_ns"] = 10_000 + np.arange(n)
    rec["compute_ns"] = 50_000
    return rec

log = RunLogger(flush_interval=0)  # every append is flushed: visible to readers
log.open_run(1, sys.argv[1], {"command": "zero-g", "mode": "zero-g", "backend": "sim",
                              "rate_hz": 1000.0, "gains": {}, "calibration": {}})
log.append(rows(0, 1000))
print("1000", flush=True)
sys.stdin.readline()
log.append(rows(1000, 500))
print("1500", flush=True)
sys.stdin.readline()
log.close_run(1, {"reason": "done"})
"""


def test_cli_reads_a_log_while_it_is_written(tmp_path: Path) -> None:
    """The real logger in another process keeps the log open (SWMR) and growing."""
    path = tmp_path / "live.h5"
    writer = subprocess.Popen(
        [sys.executable, "-c", LIVE_WRITER, str(path)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        env=dict(os.environ, PYTHONPATH=str(REPO)),
    )
    try:
        assert writer.stdout.readline().strip() == "1000"
        out = run_cli(str(path), "-o", str(tmp_path / "live.png"))
        assert out.returncode == 0, out.stderr
        assert png_size(tmp_path / "live-tracking.png") == (1800, 1500)
        assert png_size(tmp_path / "live-timing.png") == (1800, 750)
        fig = plots.tracking_figure(path)
        assert len(line(axes_by_gid(fig)["q1"], "measured").get_xdata()) == 1000
        assert "no desired trajectory" in fig.get_suptitle()
        writer.stdin.write("more\n")
        writer.stdin.flush()
        assert writer.stdout.readline().strip() == "1500"
        fig = plots.tracking_figure(path)  # the rows written since are seen
        np.testing.assert_allclose(
            line(axes_by_gid(fig)["q3"], "measured").get_ydata(),
            np.degrees(3 * np.sin(np.arange(1500) * 1e-3)),
            atol=1e-12,
        )
    finally:
        writer.communicate("done\n", timeout=60)
    assert writer.returncode == 0


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (lambda d: d / "missing.h5", "no such file"),
        (lambda d: (d / "text.h5").write_text("not hdf5") and d / "text.h5", "not an HDF5 file"),
        (lambda d: d, "not a file"),
    ],
)
def test_cli_unreadable_logs(tmp_path: Path, make, message: str) -> None:
    out = run_cli(str(make(tmp_path)))
    assert out.returncode != 0
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], out.stderr
    assert not list(tmp_path.glob("*.png"))


def test_cli_log_without_the_needed_datasets(tmp_path: Path) -> None:
    data = synthetic_run()
    del data["late_ns"]
    path = write_log(tmp_path / "old.h5", data)
    result = invoke(str(path))
    assert result.exit_code != 0
    assert result.exit_code == 2
    assert result.stderr == f"srtk: {path}: no dataset 'late_ns'; is it an srtk run log?\n"
    assert not list(tmp_path.glob("*.png"))  # nothing half-done: the tracking figure neither
    # the figure that has its data still works
    result = invoke(str(path), "--figure", "tracking")
    assert result.exit_code == 0, result.output


def test_cli_empty_log_and_wrong_shapes(tmp_path: Path) -> None:
    path = tmp_path / "empty.h5"
    with h5py.File(path, "w") as f:
        for name, row in (("t", ()), ("q", (6,)), ("q_des", (6,))):
            f.create_dataset(name, shape=(0, *row), maxshape=(None, *row), dtype="f8")
    result = invoke(str(path), "--figure", "tracking")
    assert result.exit_code != 0 and "no cycles recorded yet" in result.output
    with h5py.File(path, "a") as f:
        del f["q"]
        f.create_dataset("q", shape=(5, 3), dtype="f8")
    result = invoke(str(path), "--figure", "tracking")
    assert result.exit_code != 0
    assert "dataset 'q' has shape (5, 3), expected (N, 6)" in result.output


@pytest.mark.parametrize("name", ["fig.jpg", "fig", "fig.h5"])
def test_cli_bad_output_extension(run_log, tmp_path: Path, name: str) -> None:
    path, _ = run_log
    result = invoke(str(path), "-o", str(tmp_path / name))
    assert result.exit_code != 0
    assert "unknown figure format" in result.output and ".png, .pdf, .svg" in result.output
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.h5"]


def test_cli_output_directory_missing(run_log, tmp_path: Path) -> None:
    path, _ = run_log
    result = invoke(str(path), "-o", str(tmp_path / "no" / "fig.png"))
    assert result.exit_code != 0 and "does not exist" in result.output
    result = invoke(str(path), "-o", str(tmp_path))
    assert result.exit_code != 0 and "is a directory" in result.output
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.h5"]
