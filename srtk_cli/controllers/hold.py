"""Hold: keep the arm still at one joint position (joint PD plus gravity compensation).

tau = Kp (q_hold - q) - Kd qd + G(q): eq. (11) with a constant desired position.
The loop falls back to this mode whenever nothing else is active.
"""

from __future__ import annotations

import numpy as np

from srtk_cli.controllers.base import Controller
from srtk_cli.puma560 import gravity
from srtk_cli.types import ZERO6, ArmState, ControlOutput

# Default gains: about a 30 rad/s (5 Hz) closed loop, damping ratio ~0.8, on the simulated
# arm's inertia near READY (armature included). Stable at 1 kHz with the estimator's 100 Hz
# velocity filter and one cycle of delay.
KP_DEFAULT = np.array([3000.0, 4000.0, 1000.0, 180.0, 160.0, 180.0])  # N m/rad
KD_DEFAULT = np.array([160.0, 210.0, 50.0, 10.0, 9.0, 10.0])  # N m s/rad


def joint_pd(
    q: np.ndarray,
    qd: np.ndarray,
    q_d: np.ndarray,
    qd_d: np.ndarray,
    kp: np.ndarray,
    kd: np.ndarray,
) -> np.ndarray:
    """The feedback and gravity part of eq. (11): Kp (q_d - q) + Kd (qd_d - qd) + G(q)."""
    return kp * (q_d - q) + kd * (qd_d - qd) + gravity(q)


def _gains(value: np.ndarray | None, default: np.ndarray, name: str) -> np.ndarray:
    if value is None:
        return default.copy()
    arr = np.broadcast_to(np.asarray(value, dtype=float), (6,)).copy()
    if not np.all(np.isfinite(arr)) or np.any(arr < 0):
        raise ValueError(f"hold: {name} must be 6 finite non-negative gains, got {value!r}")
    return arr


class Hold(Controller):
    """Joint PD + gravity about a fixed position `q_hold` (rad, (6,))."""

    mode = "hold"
    requires_calibration = False

    def __init__(
        self,
        q_hold: np.ndarray,
        kp: np.ndarray | float | None = None,
        kd: np.ndarray | float | None = None,
    ) -> None:
        q = np.asarray(q_hold, dtype=float)
        if q.shape != (6,) or not np.all(np.isfinite(q)):
            raise ValueError(f"hold: q_hold must be 6 finite joint angles, got {q_hold!r}")
        self.q_hold = q.copy()
        self.q_hold.flags.writeable = False
        self.kp = _gains(kp, KP_DEFAULT, "kp")
        self.kd = _gains(kd, KD_DEFAULT, "kd")

    def update(self, state: ArmState, t: float) -> ControlOutput:
        """PD towards q_hold with gravity feed-forward."""
        tau = joint_pd(state.q, state.qd, self.q_hold, ZERO6, self.kp, self.kd)
        return ControlOutput(tau, self.q_hold, ZERO6, ZERO6)
