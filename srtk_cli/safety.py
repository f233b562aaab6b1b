"""The one place for limits: the paper's Output section safety, between controller and backend.

Every cycle `Safety.apply` checks the state and the controller's command, saturates the torque
at `tau_max` and the DAC volts at the DAC range, and returns the named faults seen. Each fault
flag has one reaction that the loop carries out:

- saturate (TORQUE_SATURATED, VOLTS_SATURATED): the limited command is applied, the run goes on;
- hold (VELOCITY, FOLLOWING_ERROR): the run ends and the arm holds its present position;
- power off (JOINT_LIMIT, NOT_FINITE, LINK_LOST, CONTROLLER_ERROR): arm power is cut and the
  brakes hold the arm where it is.

Each fault also queues an event (code, severity, joint, message), at most once per flag and
joint per run, never every cycle. Joints in events are numbered 1-6 as users name them.
"""

from __future__ import annotations

from enum import IntEnum, IntFlag
from typing import Any

import numpy as np

from srtk_cli.calibration import ArmConstants, amplifier_torque
from srtk_cli.puma560 import GEAR, QLIM
from srtk_cli.types import ZERO6, ArmState, ControlOutput


class Fault(IntFlag):
    """Safety fault flags; the cycle ring's `faults` field is a bitmask of these."""

    NONE = 0
    TORQUE_SATURATED = 1
    VOLTS_SATURATED = 2
    VELOCITY = 4
    FOLLOWING_ERROR = 8
    JOINT_LIMIT = 16
    NOT_FINITE = 32
    LINK_LOST = 64
    CONTROLLER_ERROR = 128


class Reaction(IntEnum):
    """What the loop does about a fault, in increasing severity."""

    NONE = 0
    SATURATE = 1
    HOLD = 2
    POWER_OFF = 3


REACTIONS: dict[Fault, Reaction] = {
    Fault.TORQUE_SATURATED: Reaction.SATURATE,
    Fault.VOLTS_SATURATED: Reaction.SATURATE,
    Fault.VELOCITY: Reaction.HOLD,
    Fault.FOLLOWING_ERROR: Reaction.HOLD,
    Fault.JOINT_LIMIT: Reaction.POWER_OFF,
    Fault.NOT_FINITE: Reaction.POWER_OFF,
    Fault.LINK_LOST: Reaction.POWER_OFF,
    Fault.CONTROLLER_ERROR: Reaction.POWER_OFF,
}
SEVERITY: dict[Reaction, str] = {
    Reaction.SATURATE: "warn",
    Reaction.HOLD: "fault",
    Reaction.POWER_OFF: "fault",
}


_MASKS = {r: sum(int(f) for f, rf in REACTIONS.items() if rf is r) for r in Reaction}
POWER_OFF_FLAGS = _MASKS[Reaction.POWER_OFF]
HOLD_FLAGS = _MASKS[Reaction.HOLD]


def reaction(faults: int) -> Reaction:
    """The strongest reaction any flag in a fault bitmask calls for."""
    for r in (Reaction.POWER_OFF, Reaction.HOLD, Reaction.SATURATE):
        if faults & _MASKS[r]:
            return r
    return Reaction.NONE


def fault_names(faults: int) -> list[str]:
    """The names of the flags set in a bitmask, e.g. ['JOINT_LIMIT']."""
    return [f.name for f in REACTIONS if faults & f]


class Safety:
    """Saturation and fault detection with the limits of one arm's calibration file."""

    def __init__(self, constants: ArmConstants) -> None:
        c = constants
        self.c = c
        self.q_low = QLIM[0] + c.joint_margin
        self.q_high = QLIM[1] - c.joint_margin
        self.v_max = c.dac_volts_max
        self.v_max6 = np.full(6, c.dac_volts_max)
        self.tau_low = -c.tau_max
        # Below this torque nothing saturates: not tau_max, not the DAC, not the current limit.
        self.tau_linear = np.minimum(
            c.tau_max,
            np.abs(GEAR)
            * c.torque_constant
            * np.minimum(c.current_max, c.amps_per_volt * c.dac_volts_max),
        )
        # The fast path's one test, |x - centre| <= half_width for x = (tau_cmd, q, qd,
        # q_des - q), holds only if every value is finite and clear of every limit; the
        # widths are a little narrower than the limits so that rounding cannot let a value at
        # a limit through (such a cycle takes the exact path).
        narrow = 1.0 - 1e-9
        q_mid, q_half = (self.q_high + self.q_low) / 2, (self.q_high - self.q_low) / 2
        self._centre = np.concatenate([np.zeros(6), q_mid, np.zeros(12)])
        self._half_width = narrow * np.concatenate(
            [
                self.tau_linear,
                q_half,
                np.broadcast_to(c.qd_max, 6),
                np.broadcast_to(c.following_error_max, 6),
            ]
        )
        self._x = np.empty(24)
        self._x_state = self._x[:18]
        self._x_e = self._x[18:]  # q_des - q, NaN (no desired position) counts as no error
        self._x_ok = np.empty(24, bool)
        self._suspect = np.empty(30, bool)
        self.q_low_deg = np.degrees(self.q_low)
        self.q_high_deg = np.degrees(self.q_high)
        self.fe_max_deg6 = np.full(6, np.degrees(c.following_error_max))
        self.events: list[dict[str, Any]] = []
        """Queued events {code, severity, joint, message}; the loop drains them."""
        self._seen: set[tuple[Fault, int | None]] = set()

    def begin_run(self) -> None:
        """Start a new run: every fault may raise its event once again."""
        self._seen.clear()

    def report(self, flag: Fault, joint: int | None, message: str) -> Fault:
        """Queue the event for `flag` (joint 0-based or None) unless already raised this run."""
        key = (flag, joint)
        if key not in self._seen:
            self._seen.add(key)
            self.events.append(
                {
                    "code": flag.name.lower(),
                    "severity": SEVERITY[REACTIONS[flag]],
                    "joint": None if joint is None else joint + 1,
                    "message": message,
                }
            )
        return flag

    def _check(
        self, flag: Fault, mask: np.ndarray, values: np.ndarray, limit: np.ndarray, what: str
    ) -> int:
        if not mask.any():
            return 0
        for j in np.flatnonzero(mask):
            msg = f"joint {j + 1}: {what} {values[j]:.4g} beyond {limit[j]:.4g}"
            self.report(flag, int(j), msg)
        return int(flag)

    def apply(self, state: ArmState, out: ControlOutput) -> tuple[np.ndarray, np.ndarray, int]:
        """Limit one cycle's command: return (applied torque N m, DAC volts, `Fault` bitmask)."""
        q, qd, tau_cmd = state.q, state.qd, out.tau
        x, x_e = self._x, self._x_e
        np.concatenate((tau_cmd, q, qd), out=self._x_state)
        np.subtract(out.q_des, q, x_e)
        np.subtract(x, self._centre, x)
        np.abs(x, x)
        np.fmax(x_e, 0.0, x_e)  # NaN -> 0
        if np.count_nonzero(np.less_equal(x, self._half_width, self._x_ok)) == 24:
            if not state.signals.power:  # the fast path: finite, nothing near any limit
                return ZERO6, ZERO6, 0
            return tau_cmd, tau_cmd * self.c.volts_per_nm, 0
        values = np.concatenate((q, qd, tau_cmd))
        if not np.isfinite(values).all():
            j = int(np.flatnonzero(~np.isfinite(values))[0]) % 6
            msg = f"joint {j + 1}: not finite: q={q[j]}, qd={qd[j]}, tau={tau_cmd[j]}"
            self.report(Fault.NOT_FINITE, j, msg)
            return ZERO6, ZERO6, int(Fault.NOT_FINITE)
        if not state.signals.power:
            return ZERO6, ZERO6, 0
        c = self.c
        sb = self._suspect  # the exact test of the fast path's condition
        np.greater(np.abs(tau_cmd), self.tau_linear, out=sb[0:6])
        np.less(q, self.q_low, out=sb[6:12])
        np.greater(q, self.q_high, out=sb[12:18])
        np.greater(np.abs(qd), c.qd_max, out=sb[18:24])
        # NaN (a mode without a desired position) compares False
        np.greater(np.abs(out.q_des - q), c.following_error_max, out=sb[24:30])
        if not sb.any():
            return tau_cmd, tau_cmd * c.volts_per_nm, 0
        tau = np.minimum(np.maximum(tau_cmd, self.tau_low), c.tau_max)
        volts_cmd = tau * c.volts_per_nm
        volts = np.minimum(np.maximum(volts_cmd, -self.v_max), self.v_max)
        err = np.abs(out.q_des - q)
        faults = self._check(
            Fault.TORQUE_SATURATED, tau != tau_cmd, tau_cmd, c.tau_max, "torque (N m)"
        )
        faults |= self._check(
            Fault.VOLTS_SATURATED, volts != volts_cmd, volts_cmd, self.v_max6, "DAC volts"
        )
        deg = np.degrees(q)
        faults |= self._check(Fault.JOINT_LIMIT, q < self.q_low, deg, self.q_low_deg, "angle (deg)")
        faults |= self._check(
            Fault.JOINT_LIMIT, q > self.q_high, deg, self.q_high_deg, "angle (deg)"
        )
        faults |= self._check(Fault.VELOCITY, np.abs(qd) > c.qd_max, qd, c.qd_max, "speed (rad/s)")
        faults |= self._check(
            Fault.FOLLOWING_ERROR,
            err > c.following_error_max,
            np.degrees(err),
            self.fe_max_deg6,
            "following error (deg)",
        )
        if faults & POWER_OFF_FLAGS:
            return ZERO6, ZERO6, faults
        return amplifier_torque(volts, c), volts, faults
