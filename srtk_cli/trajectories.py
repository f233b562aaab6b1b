"""The quintic point-to-point trajectory of the paper's joint control mode (section 3.3).

Two separate steps, so the Cartesian modes can reuse the second with their own duration:

- `move_duration` (eqs. 5-6): the duration of a joint move from the movement scale MS,
  in seconds per degree of the largest joint motion;
- `Quintic` (eqs. 7-10): the fifth-order polynomial from a start to an end vector (any length:
  six joint angles in rad, or a wrist-centre position in m) over a given duration, starting and
  ending at rest with zero acceleration.

Pure functions of numbers: nothing here keeps state beyond the immutable trajectory constants.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np


class Sample(NamedTuple):
    """A trajectory evaluated at time t: position, velocity (per s), acceleration (per s^2).

    Each is (n,) for a scalar t and (N, n) for N times.
    """

    position: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray


def _vector(name: str, value: np.ndarray) -> np.ndarray:
    """`value` as a read-only finite float vector, or ValueError naming `name`."""
    v = np.array(value, dtype=float)
    if v.ndim != 1 or v.size == 0:
        raise ValueError(f"{name} must be a non-empty vector, got shape {v.shape}")
    if not np.all(np.isfinite(v)):
        raise ValueError(f"{name} must be finite, got {v.tolist()}")
    v.flags.writeable = False
    return v


def move_duration(q_initial: np.ndarray, q_final: np.ndarray, ms: float) -> float:
    """Duration in s of a joint move: T = MS * delta_max, delta_max in degrees (eqs. 5-6).

    `q_initial`, `q_final` are joint angles in rad; `ms` is the movement scale in seconds per
    degree of the largest joint motion. A zero-length move takes zero time.
    """
    qi = _vector("q_initial", q_initial)
    qf = _vector("q_final", q_final)
    if qi.shape != qf.shape:
        raise ValueError(f"q_initial has shape {qi.shape} but q_final has shape {qf.shape}")
    ms = float(ms)
    if not (math.isfinite(ms) and ms > 0.0):
        raise ValueError(f"the movement scale MS must be a positive number of s/deg, got {ms}")
    delta_max = float(np.max(np.abs(np.degrees(qf - qi))))  # eq. 5, in degrees
    return ms * delta_max  # eq. 6: t_bar = t / (MS delta_max) runs from 0 to 1


class Quintic:
    """q_d(t) = q_i + sdelta (6 tb^5 - 15 tb^4 + 10 tb^3), tb = t / T (eqs. 7-8).

    Calling it with a time t in s (a scalar, or a 1-D array of N times) returns the `Sample`
    (position, velocity, acceleration). Time is clamped to [0, T]: before the start it rests at
    `start`, after the end it rests exactly at `end`. A zero-length move (start == end) may have
    T = 0; a move of non-zero length needs T > 0. The vectors are read-only.
    """

    __slots__ = ("_rest_end", "_rest_start", "delta", "duration", "end", "start")

    def __init__(self, start: np.ndarray, end: np.ndarray, duration: float) -> None:
        self.start = _vector("start", start)
        self.end = _vector("end", end)
        if self.start.shape != self.end.shape:
            raise ValueError(
                f"start has shape {self.start.shape} but end has shape {self.end.shape}"
            )
        self.duration = float(duration)
        if not (math.isfinite(self.duration) and self.duration >= 0.0):
            raise ValueError(f"duration must be a finite number of seconds >= 0, got {duration}")
        self.delta = self.end - self.start  # eq. 7: sdelta
        self.delta.flags.writeable = False
        if self.duration == 0.0 and np.any(self.delta != 0.0):
            raise ValueError("a move of non-zero length needs a positive duration")
        zero = np.zeros_like(self.start)
        zero.flags.writeable = False
        self._rest_start = Sample(self.start, zero, zero)
        self._rest_end = Sample(self.end, zero, zero)

    def __repr__(self) -> str:
        return (
            f"Quintic(start={self.start.tolist()}, end={self.end.tolist()}, "
            f"duration={self.duration!r})"
        )

    @classmethod
    def joint_move(cls, q_initial: np.ndarray, q_final: np.ndarray, ms: float) -> Quintic:
        """The joint control mode's trajectory, its duration from the movement scale (eqs. 5-10)."""
        return cls(q_initial, q_final, move_duration(q_initial, q_final, ms))

    def __call__(self, t: float | np.ndarray) -> Sample:
        """Evaluate at time `t` in s since the start (scalar: (n,) arrays; 1-D: (N, n))."""
        if isinstance(t, float) or np.ndim(t) == 0:  # the loop's case first: a plain float
            return self._at(float(t))
        return self._along(np.asarray(t, dtype=float))

    # The paper's eqs. (9)-(10) are derivatives with respect to t_bar. Per-second derivatives,
    # what a controller needs, carry the chain-rule factors 1/T and 1/T^2 (dt_bar/dt = 1/T).

    def _at(self, t: float) -> Sample:
        """One time: Python floats for the polynomial, three vector operations (loop speed)."""
        if t != t:
            raise ValueError("time t is NaN")
        T = self.duration
        if t <= 0.0:
            return self._rest_start
        if t >= T:
            return self._rest_end
        tb = t / T
        s = tb * tb * tb * (10.0 + tb * (-15.0 + 6.0 * tb))  # eq. 8
        ds = tb * tb * (30.0 + tb * (-60.0 + 30.0 * tb)) / T  # eq. 9, per second
        dds = tb * (60.0 + tb * (-180.0 + 120.0 * tb)) / (T * T)  # eq. 10, per second^2
        d = self.delta
        return Sample(self.start + s * d, ds * d, dds * d)

    def _along(self, t: np.ndarray) -> Sample:
        """N times at once: (N, n) arrays."""
        if t.ndim != 1:
            raise ValueError(f"times t must be a scalar or a 1-D array, got shape {t.shape}")
        if np.any(np.isnan(t)):
            raise ValueError("times t contain NaN")
        T = self.duration
        tb = np.clip(t / T, 0.0, 1.0) if T > 0.0 else np.ones_like(t)
        scale = 1.0 / T if T > 0.0 else 0.0  # T == 0 only for a zero-length move: at rest
        s = tb**3 * (10.0 + tb * (-15.0 + 6.0 * tb))  # eq. 8
        ds = tb**2 * (30.0 + tb * (-60.0 + 30.0 * tb)) * scale  # eq. 9, per second
        dds = tb * (60.0 + tb * (-180.0 + 120.0 * tb)) * scale**2  # eq. 10, per second^2
        d = self.delta
        position = self.start + s[:, None] * d
        position[tb >= 1.0] = self.end  # exactly at the end, not start + (end - start)
        return Sample(position, ds[:, None] * d, dds[:, None] * d)
