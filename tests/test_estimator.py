"""The estimator: pot-estimate offset (eq. 1), calibration offset, velocity filter closed forms."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from srtk_cli.backends.sim import SimArm
from srtk_cli.calibration import (
    DEFAULT_PATH,
    CalibrationFileError,
    calibrated_value,
    load_constants,
    nearest_index,
)
from srtk_cli.controllers.hold import Hold
from srtk_cli.estimator import Estimator
from srtk_cli.puma560 import GEAR, QR
from srtk_cli.safety import Safety
from srtk_cli.types import Signals

C = load_constants()
DT = 1e-3
CPR = C.counts_per_rev * GEAR / (2 * np.pi)  # counts per joint radian, from the file
A = 1.0 - math.exp(-2 * math.pi * C.velocity_cutoff_hz * DT)  # first-order low-pass gain


def signals(counter, pot_volts=None) -> Signals:
    counter = np.asarray(counter, dtype=np.int64)
    pv = np.zeros(6) if pot_volts is None else np.asarray(pot_volts, float)
    zeros = np.zeros(6, np.int64)
    return Signals(counter, zeros, zeros, pv)


def test_pot_estimate_sets_the_offset_then_encoders_track_motion():
    q_true = QR + np.radians([3.0, -2.0, 1.0, 10.0, -20.0, 30.0])
    ev_true = C.ev_zero + CPR * q_true
    pv = (ev_true - C.pi) / C.ps  # noiseless potentiometers: eq. (1) inverted
    counter0 = np.array([5, -6, 7, -8, 9, -10])
    est = Estimator(C, DT)
    for _ in range(C.pot_average_samples):
        state = est.update(signals(counter0, pv))
    np.testing.assert_allclose(state.q, q_true, atol=1e-9)
    assert not state.calibrated
    # after the averaging window the potentiometers are no longer consulted: garbage volts
    # change nothing, and q follows the encoder counts
    moved = np.array([100, -200, 300, -400, 500, -600])
    state = est.update(signals(counter0 + moved, np.full(6, 7.7)))
    np.testing.assert_allclose(state.q, q_true + moved / CPR, atol=1e-9)


def test_pot_estimate_of_the_noisy_sim_is_within_bias_and_noise():
    sim = SimArm(C, seed=21)
    est = Estimator(C, DT)
    for _ in range(C.pot_average_samples):
        state = est.update(sim.read())
    q_true, _ = sim.truth()
    n = C.pot_average_samples
    bound_counts = np.abs(C.ps) * (C.sim_pot_bias_volts + 5 * C.pot_noise_volts / np.sqrt(n)) + 1
    assert np.all(np.abs(state.q - q_true) * np.abs(CPR) <= bound_counts)
    # well inside half an index-pulse spacing, so calibration (eq. 2) finds the right pulse
    assert np.all(bound_counts < C.e_delta / 2)


def test_calibration_offset_replaces_the_pot_estimate():
    est = Estimator(C, DT)
    counter = np.array([1000, 2000, 3000, 4000, 5000, 6000])
    est.update(signals(counter, np.full(6, 5.0)))
    offset = np.array([10.5, -20.0, 30.0, -40.0, 50.0, -60.0])
    est.set_calibration(offset)
    state = est.update(signals(counter, np.full(6, 1.0)))
    assert state.calibrated
    np.testing.assert_allclose(state.q, (counter + offset - C.ev_zero) / CPR, atol=1e-12)
    for bad in ([1, 2, 3], [np.nan] * 6):
        with pytest.raises(ValueError, match="6 finite counts"):
            est.set_calibration(bad)


def test_velocity_step_response_is_the_first_order_closed_form():
    est = Estimator(C, DT)
    k = np.array([3, -5, 8, 13, -21, 34])  # counts per cycle: a step in velocity
    v = k / CPR / DT
    est.update(signals(np.zeros(6)))
    for n in range(1, 60):
        qd = est.update(signals(k * n)).qd
        np.testing.assert_allclose(qd, v * (1 - (1 - A) ** n), rtol=1e-9, atol=1e-12)
    # the filter's -3 dB bandwidth is the file's cut-off: its time constant 1 / (2 pi fc)
    tau_cycles = 1.0 / (2 * math.pi * C.velocity_cutoff_hz * DT)
    assert -1.0 / math.log(1 - A) == pytest.approx(tau_cycles, rel=1e-12)


def test_velocity_ramp_response_is_the_first_order_closed_form():
    est = Estimator(C, DT)
    j = np.array([1, 2, -3, 4, -5, 6])  # counts per cycle^2: constant acceleration
    est.update(signals(np.zeros(6)))
    for n in range(1, 80):
        counter = j * n * (n + 1) // 2  # difference at cycle n: j * n
        qd = est.update(signals(counter)).qd
        r = j / CPR / DT  # raw-velocity increment per cycle
        expected = r * (n - (1 - A) / A * (1 - (1 - A) ** n))
        np.testing.assert_allclose(qd, expected, rtol=1e-9, atol=1e-12)
    # steady lag behind the ramp: (1 - a) / a cycles
    np.testing.assert_allclose(r * n - qd, r * (1 - A) / A, rtol=1e-3)


# -- the calibration mathematics (eqs. 2-3) on the simulated arm, and the calibration file ----


@given(
    k=st.integers(-100, 100),
    frac=st.floats(-0.499, 0.499),
    joint=st.integers(0, 5),
)
def test_nearest_index_recovers_the_true_pulse_from_an_estimate_within_half_a_spacing(
    k, frac, joint
):
    pulse = C.e_first + k * C.e_delta
    estimate = pulse + np.round(frac * C.e_delta)  # counts are integers
    assert nearest_index(estimate, C)[joint] == pulse[joint]  # eq. (2)
    assert calibrated_value(pulse, estimate + 7, estimate)[joint] == pulse[joint] + 7  # eq. (3)


def test_index_pulse_calibration_of_the_simulated_arm_makes_q_exact():
    sim = SimArm(C, seed=33)
    est = Estimator(C, DT)
    safety = Safety(C)
    for _ in range(C.pot_average_samples):
        state = est.update(sim.read())
    q_start = state.q.copy()
    pot_offset = est.offset.copy()
    sim.set_power(True)
    found = np.full(6, np.nan)  # raw counter latched at the first index pulse per joint
    for n in range(2000):
        state = est.update(sim.read())
        sig = state.signals
        new = np.isnan(found) & (sig.index_seq > 0)
        found[new] = sig.index_count[new]
        if not np.isnan(found).any():
            break
        # ramp every joint up by 0.2 rad (more than one pulse spacing) in 0.5 s
        target = Hold(q_start + 0.2 * min(n * DT / 0.5, 1.0))
        _, volts, _ = safety.apply(state, target.update(state, n * DT))
        sim.write(volts)
    assert not np.isnan(found).any(), "every joint must have met an index pulse"
    ev_at_index = found + pot_offset  # the pulse in the pot-estimated EV terms
    ev_at_nindex = nearest_index(ev_at_index, C)  # eq. (2)
    # eq. (3): EV_calibrated = EV_atNIndex + EV_present - EV_atIndex, with raw counters
    est.set_calibration(calibrated_value(ev_at_nindex, 0.0, found))
    state = est.update(sim.read())
    q_true, _ = sim.truth()
    assert state.calibrated
    assert np.all(np.abs((state.q - q_true) * CPR) < 1.0)  # within one encoder count


def test_the_calibration_file_is_validated_with_clear_messages(tmp_path):
    text = DEFAULT_PATH.read_text()
    cases = {
        "counts_per_rev = [4000, 4000, 4000, 4000, 4000, 4000]": (
            "",
            r"missing \[encoder\] counts_per_rev",
        ),
        "ps = [": ("ps = [1, 2, 3]\nps_old = [", r"\[potentiometer\] ps must be 6 finite"),
        "substeps = 2": ("substeps = 0", "must be >= 1"),
        "volts_range = [0.0, 10.0]": ("volts_range = [10.0, 0.0]", "low < high"),
    }
    for old, (new, message) in cases.items():
        assert old in text
        bad = tmp_path / "bad.toml"
        bad.write_text(text.replace(old, new, 1))
        with pytest.raises(CalibrationFileError, match=message):
            load_constants(bad)
    (tmp_path / "junk.toml").write_text("[encoder\n")
    with pytest.raises(CalibrationFileError, match="not valid TOML"):
        load_constants(tmp_path / "junk.toml")
    with pytest.raises(CalibrationFileError, match="not found"):
        load_constants(tmp_path / "absent.toml")
    c = load_constants(DEFAULT_PATH)
    np.testing.assert_allclose(c.counts_per_rad, CPR, rtol=1e-15)
    # full DAC scale asks for more than the current limit, which gives about the peak torque
    assert np.all(c.amps_per_volt * c.dac_volts_max > c.current_max)
    np.testing.assert_allclose(
        np.abs(GEAR) * c.torque_constant * c.current_max, c.tau_max, rtol=0.01
    )
