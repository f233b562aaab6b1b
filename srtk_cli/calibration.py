"""Arm constants from a calibration file, and the calibration mathematics (paper eqs. 1-3).

A calibration file (TOML, see `calibration/puma560-sim.toml`) holds every constant of one arm:
encoders, index pulses, potentiometers, amplifiers, limits, the estimator's settings and, for
the simulated arm, how its hidden power-on state is drawn. `load_constants` validates it and
returns an immutable `ArmConstants`; the functions below are pure.
"""

from __future__ import annotations

import sys
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from srtk_cli.puma560 import GEAR

DEFAULT_FILE = "puma560-sim.toml"


def _default_path() -> Path:
    """The simulated arm's file: in the checkout's `calibration/` (an editable install), else
    where `pip install` puts the project's data files, `<prefix>/share/srtk/calibration/`."""
    checkout = Path(__file__).resolve().parent.parent / "calibration" / DEFAULT_FILE
    installed = Path(sys.prefix) / "share" / "srtk" / "calibration" / DEFAULT_FILE
    return checkout if checkout.exists() or not installed.exists() else installed


DEFAULT_PATH = _default_path()


class CalibrationFileError(ValueError):
    """A calibration file is missing, malformed, or has a wrong or missing constant."""


@dataclass(frozen=True)
class ArmConstants:
    """The constants of one arm (arrays are per joint, shape (6,), read-only)."""

    source: str  # the file they were read from
    arm: str
    counts_per_rev: np.ndarray  # counts per motor revolution
    ev_zero: np.ndarray  # counts: EV at q = 0
    counts_per_rad: np.ndarray  # counts per joint radian, signed (counts_per_rev * GEAR / 2 pi)
    e_first: np.ndarray  # counts: EV of the first index pulse from the lower limit
    e_delta: np.ndarray  # counts between index pulses
    ps: np.ndarray  # counts/V, eq. (1)
    pi: np.ndarray  # counts, eq. (1)
    pot_noise_volts: np.ndarray  # V rms
    pot_volts_range: tuple[float, float]  # V
    dac_volts_max: float  # V: the DAC spans +-dac_volts_max
    dac_bits: int
    amps_per_volt: np.ndarray  # A/V
    current_max: np.ndarray  # A
    torque_constant: np.ndarray  # motor N m/A
    volts_per_nm: np.ndarray  # V per joint N m below current saturation (signed)
    tau_max: np.ndarray  # N m
    joint_margin: float  # rad
    qd_max: np.ndarray  # rad/s
    following_error_max: float  # rad
    velocity_cutoff_hz: float  # Hz
    pot_average_samples: int
    sim_pose_spread: float  # rad
    sim_counter_start_range: tuple[int, int]  # counts
    sim_pot_bias_volts: float  # V
    sim_substeps: int

    def as_dict(self) -> dict[str, Any]:
        """JSON-serialisable copy (for log attributes and status)."""
        return {
            k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in self.__dict__.items()
        }


def _get(doc: dict, path: Path, section: str, key: str) -> Any:
    try:
        return doc[section][key]
    except (KeyError, TypeError):
        raise CalibrationFileError(f"{path}: missing [{section}] {key}") from None


def _array(doc: dict, path: Path, section: str, key: str, positive: bool = False) -> np.ndarray:
    value = _get(doc, path, section, key)
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise CalibrationFileError(f"{path}: [{section}] {key} must be numbers") from None
    if arr.shape != (6,) or not np.all(np.isfinite(arr)):
        raise CalibrationFileError(
            f"{path}: [{section}] {key} must be 6 finite numbers, got {value!r}"
        )
    if positive and np.any(arr <= 0):
        raise CalibrationFileError(f"{path}: [{section}] {key} must be positive, got {value!r}")
    arr.flags.writeable = False
    return arr


def _scalar(doc: dict, path: Path, section: str, key: str, kind: type = float) -> Any:
    value = _get(doc, path, section, key)
    if isinstance(value, bool) or not isinstance(value, int | float) or value < 0:
        raise CalibrationFileError(
            f"{path}: [{section}] {key} must be a non-negative number, got {value!r}"
        )
    if kind is int and value != int(value):
        raise CalibrationFileError(f"{path}: [{section}] {key} must be an integer, got {value!r}")
    return kind(value)


def _pair(doc: dict, path: Path, section: str, key: str, kind: type = float) -> tuple:
    value = _get(doc, path, section, key)
    if (
        not isinstance(value, list)
        or len(value) != 2
        or not all(isinstance(v, int | float) for v in value)
        or not value[0] < value[1]
    ):
        raise CalibrationFileError(
            f"{path}: [{section}] {key} must be [low, high] with low < high, got {value!r}"
        )
    return kind(value[0]), kind(value[1])


def _readonly(arr: np.ndarray) -> np.ndarray:
    arr.flags.writeable = False
    return arr


def read_toml(path: Path, kind: str, error: type[ValueError] = ValueError) -> dict[str, Any]:
    """Parse a TOML file of the given kind ("gains file", ...), raising `error` with a message
    that names the file for a missing file or bad TOML."""
    try:
        with path.open("rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise error(f"{kind} not found: {path}") from None
    except tomllib.TOMLDecodeError as exc:
        raise error(f"{path}: not valid TOML: {exc}") from None


def load_constants(path: Path | None = None) -> ArmConstants:
    """Read and validate a calibration file (None: the default simulated arm's)."""
    path = DEFAULT_PATH if path is None else Path(path)
    doc = read_toml(path, "calibration file", CalibrationFileError)
    counts_per_rev = _array(doc, path, "encoder", "counts_per_rev", positive=True)
    amps_per_volt = _array(doc, path, "amplifier", "amps_per_volt", positive=True)
    torque_constant = _array(doc, path, "amplifier", "torque_constant", positive=True)
    substeps = _scalar(doc, path, "sim", "substeps", int)
    samples = _scalar(doc, path, "estimator", "pot_average_samples", int)
    if substeps < 1 or samples < 1:
        raise CalibrationFileError(f"{path}: substeps and pot_average_samples must be >= 1")
    return ArmConstants(
        source=str(path),
        arm=str(doc.get("arm", path.stem)),
        counts_per_rev=counts_per_rev,
        ev_zero=_array(doc, path, "encoder", "ev_zero"),
        counts_per_rad=_readonly(counts_per_rev * GEAR / (2 * np.pi)),
        e_first=_array(doc, path, "index", "e_first"),
        e_delta=_array(doc, path, "index", "e_delta", positive=True),
        ps=_array(doc, path, "potentiometer", "ps"),
        pi=_array(doc, path, "potentiometer", "pi"),
        pot_noise_volts=_array(doc, path, "potentiometer", "noise_volts"),
        pot_volts_range=_pair(doc, path, "potentiometer", "volts_range"),
        dac_volts_max=_scalar(doc, path, "amplifier", "dac_volts_max"),
        dac_bits=_scalar(doc, path, "amplifier", "dac_bits", int),
        amps_per_volt=amps_per_volt,
        current_max=_array(doc, path, "amplifier", "current_max", positive=True),
        torque_constant=torque_constant,
        volts_per_nm=_readonly(1.0 / (GEAR * torque_constant * amps_per_volt)),
        tau_max=_array(doc, path, "limits", "tau_max", positive=True),
        joint_margin=np.radians(_scalar(doc, path, "limits", "joint_margin_deg")),
        qd_max=_array(doc, path, "limits", "qd_max", positive=True),
        following_error_max=np.radians(_scalar(doc, path, "limits", "following_error_max_deg")),
        velocity_cutoff_hz=_scalar(doc, path, "estimator", "velocity_cutoff_hz"),
        pot_average_samples=samples,
        sim_pose_spread=np.radians(_scalar(doc, path, "sim", "pose_spread_deg")),
        sim_counter_start_range=_pair(doc, path, "sim", "counter_start_range", int),
        sim_pot_bias_volts=_scalar(doc, path, "sim", "pot_bias_volts"),
        sim_substeps=substeps,
    )


def pot_estimate(pv: np.ndarray, c: ArmConstants) -> np.ndarray:
    """Encoder value estimated from potentiometer volts, counts."""
    return c.ps * pv + c.pi  # eq. (1)


def nearest_index(ev_at_index: np.ndarray, c: ArmConstants) -> np.ndarray:
    """The true encoder value of the index pulse nearest an (estimated) EV, counts."""
    return np.floor((ev_at_index - c.e_first) / c.e_delta + 0.5) * c.e_delta + c.e_first  # eq. (2)


def calibrated_value(
    ev_at_nindex: np.ndarray, ev_present: np.ndarray, ev_at_index: np.ndarray
) -> np.ndarray:
    """Calibrated present encoder value from the index pulse seen and its true value, counts."""
    return ev_at_nindex + ev_present - ev_at_index  # eq. (3)


def ev_to_q(ev: np.ndarray, c: ArmConstants) -> np.ndarray:
    """Joint angles (rad) from encoder values (counts)."""
    return (ev - c.ev_zero) / c.counts_per_rad


def q_to_ev(q: np.ndarray, c: ArmConstants) -> np.ndarray:
    """Encoder values (counts, not rounded) from joint angles (rad)."""
    return c.ev_zero + c.counts_per_rad * q


def amplifier_torque(volts: np.ndarray, c: ArmConstants) -> np.ndarray:
    """Joint torque (N m) an amplifier delivers for DAC volts, with its current limit."""
    current = np.minimum(np.maximum(c.amps_per_volt * volts, -c.current_max), c.current_max)
    return GEAR * c.torque_constant * current
