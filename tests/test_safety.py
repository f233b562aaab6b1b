"""Safety: each fault flag, its reaction and its event; saturation values from the file."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from srtk_cli.calibration import load_constants
from srtk_cli.puma560 import GEAR, QLIM, QR
from srtk_cli.safety import (
    HOLD_FLAGS,
    POWER_OFF_FLAGS,
    REACTIONS,
    Fault,
    Reaction,
    Safety,
    reaction,
)
from srtk_cli.types import ArmState, ControlOutput, Signals

C = load_constants()
# joint torque per DAC volt below current saturation, and the current-limited torque
NM_PER_VOLT = GEAR * C.torque_constant * C.amps_per_volt
TAU_CURRENT_LIMIT = np.abs(GEAR) * C.torque_constant * C.current_max


def state(q=QR, qd=None, power=True) -> ArmState:
    z = np.zeros(6, np.int64)
    sig = Signals(z, z, z, np.zeros(6), power=power, brakes=not power)
    return ArmState(
        np.array(q, float), np.zeros(6) if qd is None else np.array(qd, float), True, sig
    )


def out(tau, q_des=None) -> ControlOutput:
    if q_des is None:
        return ControlOutput(np.asarray(tau, float))
    return ControlOutput(np.asarray(tau, float), q_des=np.asarray(q_des, float))


def test_a_command_within_limits_passes_unchanged():
    tau = np.array([10.0, -50.0, 20.0, 1.0, -2.0, 3.0])
    applied, volts, faults = Safety(C).apply(state(), out(tau, q_des=QR + 0.01))
    assert faults == 0
    np.testing.assert_allclose(volts, tau / NM_PER_VOLT, rtol=1e-12)
    np.testing.assert_allclose(applied, tau, rtol=1e-12)


def test_torque_saturates_at_tau_max_and_raises_one_event_per_joint_per_run():
    safety = Safety(C)
    tau = 3.0 * C.tau_max * np.array([1, -1, 1, -1, 1, -1])
    for _ in range(50):
        applied, volts, faults = safety.apply(state(), out(tau))
    assert faults == Fault.TORQUE_SATURATED
    assert reaction(faults) is Reaction.SATURATE
    expected = np.sign(tau) * np.minimum(C.tau_max, TAU_CURRENT_LIMIT)
    np.testing.assert_allclose(applied, expected, rtol=1e-12)
    np.testing.assert_allclose(volts, np.sign(tau) * C.tau_max / NM_PER_VOLT, rtol=1e-12)
    assert np.all(np.abs(volts) <= C.dac_volts_max)
    events = safety.events
    assert [e["joint"] for e in events] == [1, 2, 3, 4, 5, 6]  # once each, numbered 1-6
    assert all(e["code"] == "torque_saturated" and e["severity"] == "warn" for e in events)
    safety.events.clear()
    safety.apply(state(), out(tau))
    assert safety.events == []
    safety.begin_run()
    safety.apply(state(), out(tau))
    assert len(safety.events) == 6


def test_volts_saturate_at_the_dac_range():
    loose = dataclasses.replace(C, tau_max=np.full(6, 1e4))  # let torque through to the DAC
    tau = 2.0 * TAU_CURRENT_LIMIT * np.sign(GEAR)
    applied, volts, faults = Safety(loose).apply(state(), out(tau))
    assert faults == Fault.VOLTS_SATURATED
    np.testing.assert_array_equal(volts, np.full(6, C.dac_volts_max))
    # 10 V asks for 120 % of the current limit: the amplifier delivers the limit
    np.testing.assert_allclose(applied, TAU_CURRENT_LIMIT * np.sign(GEAR), rtol=1e-12)


@pytest.mark.parametrize("joint", range(6))
@pytest.mark.parametrize("side", [0, 1])
def test_within_the_margin_of_a_joint_limit_cuts_power(joint, side):
    q = QR.copy()
    inside = C.joint_margin * 0.5
    q[joint] = QLIM[side, joint] + (inside if side == 0 else -inside)
    safety = Safety(C)
    applied, volts, faults = safety.apply(state(q), out(np.ones(6)))
    assert faults == Fault.JOINT_LIMIT and reaction(faults) is Reaction.POWER_OFF
    np.testing.assert_array_equal(volts, 0.0)
    np.testing.assert_array_equal(applied, 0.0)
    assert safety.events[0]["joint"] == joint + 1 and safety.events[0]["severity"] == "fault"
    # just outside the margin is fine, and an unpowered arm is on its brakes anyway
    q[joint] = QLIM[side, joint] + (2 * inside if side == 0 else -2 * inside) * 1.01
    assert Safety(C).apply(state(q), out(np.ones(6)))[2] == 0
    q[joint] = QLIM[side, joint]
    assert Safety(C).apply(state(q, power=False), out(np.ones(6)))[2] == 0


def test_overspeed_stops_and_holds():
    qd = np.zeros(6)
    qd[4] = -1.01 * C.qd_max[4]
    tau = np.full(6, 1.0)
    safety = Safety(C)
    applied, _volts, faults = safety.apply(state(qd=qd), out(tau))
    assert faults == Fault.VELOCITY and reaction(faults) is Reaction.HOLD
    np.testing.assert_allclose(applied, tau, rtol=1e-12)  # still commanded until the hold
    assert safety.events[0]["joint"] == 5 and safety.events[0]["code"] == "velocity"


def test_following_error_stops_and_holds_and_nan_desired_is_no_error():
    q_des = QR.copy()
    q_des[1] += C.following_error_max * 1.01
    safety = Safety(C)
    faults = safety.apply(state(), out(np.zeros(6), q_des=q_des))[2]
    assert faults == Fault.FOLLOWING_ERROR and reaction(faults) is Reaction.HOLD
    assert safety.events[0]["joint"] == 2
    q_des[1] = QR[1] + C.following_error_max * 0.99
    assert Safety(C).apply(state(), out(np.zeros(6), q_des=q_des))[2] == 0
    assert Safety(C).apply(state(), out(np.zeros(6)))[2] == 0  # q_des NaN: no desired position


@pytest.mark.parametrize("where", ["q", "qd", "tau"])
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
@pytest.mark.parametrize("power", [True, False])
def test_anything_not_finite_cuts_power(where, bad, power):
    q, qd, tau = QR.copy(), np.zeros(6), np.ones(6)
    {"q": q, "qd": qd, "tau": tau}[where][3] = bad
    safety = Safety(C)
    applied, volts, faults = safety.apply(state(q, qd, power), out(tau))
    assert faults == Fault.NOT_FINITE and reaction(faults) is Reaction.POWER_OFF
    np.testing.assert_array_equal(volts, 0.0)
    np.testing.assert_array_equal(applied, 0.0)
    assert safety.events[0]["joint"] == 4 and safety.events[0]["code"] == "not_finite"


def test_huge_but_finite_values_are_saturated_not_called_non_finite():
    tau = np.full(6, 1e308)
    applied, _, faults = Safety(C).apply(state(), out(tau))
    assert faults == Fault.TORQUE_SATURATED
    np.testing.assert_allclose(applied, np.minimum(C.tau_max, TAU_CURRENT_LIMIT), rtol=1e-12)


def test_every_flag_has_a_reaction_and_the_strongest_wins():
    assert set(REACTIONS) == {f for f in Fault if f}
    assert REACTIONS[Fault.LINK_LOST] is Reaction.POWER_OFF
    assert REACTIONS[Fault.CONTROLLER_ERROR] is Reaction.POWER_OFF
    assert reaction(0) is Reaction.NONE
    both = Fault.TORQUE_SATURATED | Fault.VELOCITY | Fault.JOINT_LIMIT
    assert reaction(both) is Reaction.POWER_OFF
    assert reaction(Fault.TORQUE_SATURATED | Fault.FOLLOWING_ERROR) is Reaction.HOLD
    assert HOLD_FLAGS & POWER_OFF_FLAGS == 0
