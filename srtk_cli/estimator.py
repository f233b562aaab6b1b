"""Joint state from the arm's signals: positions from encoders, velocity by filtered differences.

Position: EV = encoder counter + offset (counts), q = (EV - ev_zero) / counts_per_rad. Before
calibration the offset comes from the potentiometers: the mean of eq. (1) minus the counter over
the first `pot_average_samples` readings (q is the running estimate while they accumulate), so
q = pot estimate + encoder motion since. `set_calibration` replaces it by the offset found from
the index pulses (eqs. 2-3), after which the state is marked calibrated.

Velocity: the backward difference of q, low-passed by a first-order filter
y[k] = y[k-1] + a (v[k] - y[k-1]), a = 1 - exp(-2 pi fc dt): a -3 dB bandwidth of fc
(`velocity_cutoff_hz`, 100 Hz by default; time constant 1.6 ms). One encoder count (~2.5e-5 rad)
per cycle is 0.025 rad/s of raw difference; the filter passes a fraction sqrt(a / (2 - a))
(~0.56 at 100 Hz) of that white quantisation noise.
"""

from __future__ import annotations

import math

import numpy as np

from srtk_cli.calibration import ArmConstants, pot_estimate
from srtk_cli.types import ArmState, Signals


def velocity_filter_gain(cutoff_hz: float, dt: float) -> float:
    """The first-order low-pass coefficient a for a cut-off (Hz) at sample time dt (s)."""
    return 1.0 - math.exp(-2.0 * math.pi * cutoff_hz * dt)


class Estimator:
    """Stateful conversion of `Signals` to `ArmState`, one call per cycle."""

    def __init__(self, constants: ArmConstants, dt: float = 0.001) -> None:
        self.c = constants
        self.dt = dt
        self.alpha = velocity_filter_gain(constants.velocity_cutoff_hz, dt)
        self.offset = np.zeros(6)  # counts: EV = counter + offset
        self.calibrated = False
        self._samples = 0
        self._pot_sum = np.zeros(6)
        self._counter_prev: np.ndarray | None = None
        self._qd = np.zeros(6)  # replaced each cycle, never mutated: handed out uncopied
        self._inv_cpr = 1.0 / constants.counts_per_rad
        # y[k] = (1 - a) y[k-1] + a v[k], v[k] = (counter[k] - counter[k-1]) / (cpr dt)
        self._keep = 1.0 - self.alpha
        self._qd_gain = self.alpha * self._inv_cpr / dt

    def set_calibration(self, offset_counts: np.ndarray) -> None:
        """Use a calibrated offset (counts, EV_calibrated = counter + offset) from now on."""
        off = np.asarray(offset_counts, dtype=float)
        if off.shape != (6,) or not np.all(np.isfinite(off)):
            raise ValueError(f"calibration offsets must be 6 finite counts, got {offset_counts!r}")
        self.offset = off.copy()
        self.calibrated = True

    def update(self, signals: Signals) -> ArmState:
        """Estimate q and qd from one reading."""
        counter = signals.encoder
        if not self.calibrated and self._samples < self.c.pot_average_samples:
            self._pot_sum += pot_estimate(signals.pot_volts, self.c) - counter
            self._samples += 1
            self.offset = self._pot_sum / self._samples
        prev = self._counter_prev
        if prev is not None:
            qd = (counter - prev) * self._qd_gain
            qd += self._keep * self._qd
            self._qd = qd
        self._counter_prev = counter.copy()
        q = counter + self.offset
        q -= self.c.ev_zero
        q *= self._inv_cpr
        return ArmState(q, self._qd, self.calibrated, signals)
