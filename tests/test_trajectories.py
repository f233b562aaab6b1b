"""The quintic trajectory (paper eqs. 5-10) against closed-form expectations."""

from __future__ import annotations

import math
import pickle
import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from srtk_cli.trajectories import Quintic, move_duration

QI = np.radians([10.0, -20.0, 30.0, 0.0, 45.0, -90.0])
QF = np.radians([40.0, 25.0, -30.0, 0.0, 50.0, 90.0])  # largest motion: joint 6, 180 deg
MS = 0.02  # s/deg: T = 3.6 s
T = 3.6


@pytest.fixture
def traj() -> Quintic:
    return Quintic.joint_move(QI, QF, MS)


def boundary_value_quintic(p0: float, p1: float, duration: float) -> np.ndarray:
    """Polynomial coefficients (highest first) fixed by rest-to-rest boundary conditions.

    An independent reference: solve the 6x6 system p(0)=p0, p(T)=p1, p'(0)=p'(T)=0,
    p''(0)=p''(T)=0 rather than use the paper's closed form.
    """
    rows = []
    rhs = []
    for tt, value in ((0.0, p0), (duration, p1)):
        rows.append([tt**k for k in range(6)])
        rhs.append(value)
        rows.append([k * tt ** (k - 1) if k >= 1 else 0.0 for k in range(6)])
        rhs.append(0.0)
        rows.append([k * (k - 1) * tt ** (k - 2) if k >= 2 else 0.0 for k in range(6)])
        rhs.append(0.0)
    return np.linalg.solve(np.array(rows), np.array(rhs))[::-1]


def test_duration_from_movement_scale() -> None:
    # eq. 5-6: the largest |delta| in degrees (joint 6: 180 deg, a negative one elsewhere)
    assert move_duration(QI, QF, MS) == pytest.approx(T, rel=1e-15)
    assert move_duration(QF, QI, MS) == pytest.approx(T, rel=1e-15)
    assert move_duration(np.zeros(6), np.radians([0, 0, -12.5, 0, 0, 0]), 0.1) == pytest.approx(
        1.25, rel=1e-15
    )
    assert Quintic.joint_move(QI, QF, MS).duration == pytest.approx(T, rel=1e-15)


def test_end_points_at_rest(traj: Quintic) -> None:
    for t in (0.0, -1.0, -np.inf):
        q, qd, qdd = traj(t)
        np.testing.assert_array_equal(q, QI)
        np.testing.assert_array_equal(qd, 0.0)
        np.testing.assert_array_equal(qdd, 0.0)
    for t in (traj.duration, traj.duration + 5.0, np.inf):
        q, qd, qdd = traj(t)
        np.testing.assert_array_equal(q, QF)  # exactly, not start + (end - start)
        np.testing.assert_array_equal(qd, 0.0)
        np.testing.assert_array_equal(qdd, 0.0)
    # just inside the ends the motion has begun and has not finished
    moving = QF != QI
    assert np.all(traj(1e-3).velocity[moving] != 0.0)
    assert np.all(traj(T - 1e-3).position[moving] != QF[moving])


def test_midpoint(traj: Quintic) -> None:
    q, qd, qdd = traj(T / 2)
    delta = QF - QI
    np.testing.assert_allclose(q, QI + delta / 2, rtol=0, atol=1e-15)
    # peak velocity 30/16 = 1.875 sdelta / T, per second (not per unit t_bar)
    np.testing.assert_allclose(qd, 1.875 * delta / T, rtol=1e-14, atol=1e-16)
    np.testing.assert_allclose(qdd, 0.0, atol=1e-14)


def test_peak_acceleration(traj: Quintic) -> None:
    delta = QF - QI
    a_peak = 10.0 / math.sqrt(3.0) * delta / T**2
    for tb, sign in ((0.5 - math.sqrt(3) / 6, 1.0), (0.5 + math.sqrt(3) / 6, -1.0)):
        qdd = traj(tb * T).acceleration
        np.testing.assert_allclose(qdd, sign * a_peak, rtol=1e-13, atol=1e-16)
    # and nothing on a fine grid exceeds it
    grid = traj(np.linspace(0.0, T, 20001))
    j = int(np.argmax(np.abs(delta)))
    assert np.max(np.abs(grid.acceleration[:, j])) <= abs(a_peak[j]) * (1 + 1e-12)
    assert np.max(np.abs(grid.velocity[:, j])) <= 1.875 * abs(delta[j]) / T * (1 + 1e-12)


def test_matches_boundary_value_reference(traj: Quintic) -> None:
    t = np.linspace(0.0, T, 37)
    q, qd, qdd = traj(t)
    for j in range(6):
        c = boundary_value_quintic(QI[j], QF[j], T)
        np.testing.assert_allclose(q[:, j], np.polyval(c, t), rtol=0, atol=1e-12)
        np.testing.assert_allclose(qd[:, j], np.polyval(np.polyder(c), t), rtol=0, atol=1e-12)
        np.testing.assert_allclose(qdd[:, j], np.polyval(np.polyder(c, 2), t), rtol=0, atol=1e-11)


def test_derivatives_are_per_second(traj: Quintic) -> None:
    # central differences of position and velocity, h = 1 us (error O(h^2) ~ 1e-12)
    h = 1e-6
    t = np.linspace(0.05, T - 0.05, 41)
    num_v = (traj(t + h).position - traj(t - h).position) / (2 * h)
    num_a = (traj(t + h).velocity - traj(t - h).velocity) / (2 * h)
    np.testing.assert_allclose(traj(t).velocity, num_v, rtol=0, atol=1e-8)
    np.testing.assert_allclose(traj(t).acceleration, num_a, rtol=0, atol=1e-7)


def test_vectorised_equals_scalar(traj: Quintic) -> None:
    t = np.array([-0.5, 0.0, 0.3, 1.1, T / 2, 2.9, T, T + 1.0])
    many = traj(t)
    assert many.position.shape == (8, 6)
    for k, tk in enumerate(t):
        one = traj(float(tk))
        assert one.position.shape == (6,)
        for a, b in zip(many, one, strict=True):
            np.testing.assert_allclose(a[k], b, rtol=1e-15, atol=1e-15)
    # numpy scalars and 0-d arrays are scalar times too
    assert traj(np.float64(1.0)).position.shape == (6,)
    assert traj(np.array(1.0)).position.shape == (6,)


def test_zero_length_move() -> None:
    q = np.radians([5.0, 90.0, -90.0, 0.0, 10.0, 0.0])
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no division-by-zero warning either
        assert move_duration(q, q, 0.05) == 0.0
        traj = Quintic.joint_move(q, q.copy(), 0.05)
        assert traj.duration == 0.0
        for t in (0.0, 1.0, -1.0):
            pos, vel, acc = traj(t)
            np.testing.assert_array_equal(pos, q)
            np.testing.assert_array_equal(vel, 0.0)
            np.testing.assert_array_equal(acc, 0.0)
        many = traj(np.array([-1.0, 0.0, 2.0]))
        np.testing.assert_array_equal(many.position, np.tile(q, (3, 1)))
        np.testing.assert_array_equal(many.velocity, 0.0)
        np.testing.assert_array_equal(many.acceleration, 0.0)


def test_cartesian_vectors_with_given_duration() -> None:
    x0 = np.array([0.45, -0.15, 1.10])
    x1 = np.array([0.30, 0.20, 0.90])
    traj = Quintic(x0, x1, 2.0)
    pos, vel, acc = traj(1.0)
    assert pos.shape == vel.shape == acc.shape == (3,)
    np.testing.assert_allclose(pos, (x0 + x1) / 2, atol=1e-15)
    np.testing.assert_allclose(vel, 1.875 * (x1 - x0) / 2.0, rtol=1e-14)
    np.testing.assert_array_equal(traj(2.0).position, x1)


def test_pickles_for_the_loop(traj: Quintic) -> None:
    copy = pickle.loads(pickle.dumps(traj))
    for a, b in zip(copy(1.234), traj(1.234), strict=True):
        np.testing.assert_array_equal(a, b)


def test_results_cannot_corrupt_the_trajectory(traj: Quintic) -> None:
    with pytest.raises(ValueError):
        traj(100.0).position[0] = 1.0  # the resting end point is shared: read-only
    np.testing.assert_array_equal(traj(100.0).position, QF)


@pytest.mark.parametrize("ms", [0.0, -0.1, math.nan, math.inf])
def test_bad_movement_scale(ms: float) -> None:
    with pytest.raises(ValueError, match="movement scale"):
        move_duration(QI, QF, ms)


@pytest.mark.parametrize(
    ("start", "end", "match"),
    [
        (np.zeros(6), np.zeros(5), "shape"),
        (np.zeros((2, 3)), np.zeros((2, 3)), "vector"),
        (np.zeros(0), np.zeros(0), "vector"),
        (np.array([0, 0, np.nan, 0, 0, 0]), np.zeros(6), "finite"),
        (np.zeros(6), np.array([0, 0, 0, np.inf, 0, 0]), "finite"),
    ],
)
def test_bad_vectors(start: np.ndarray, end: np.ndarray, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        Quintic.joint_move(start, end, 0.05)
    with pytest.raises(ValueError, match=match):
        Quintic(start, end, 1.0)


def test_bad_duration_and_times(traj: Quintic) -> None:
    with pytest.raises(ValueError, match="duration"):
        Quintic(QI, QF, -1.0)
    with pytest.raises(ValueError, match="duration"):
        Quintic(QI, QF, math.nan)
    with pytest.raises(ValueError, match="positive duration"):
        Quintic(QI, QF, 0.0)
    with pytest.raises(ValueError, match="NaN"):
        traj(math.nan)
    with pytest.raises(ValueError, match="NaN"):
        traj(np.array([0.0, math.nan]))
    with pytest.raises(ValueError, match="1-D"):
        traj(np.zeros((2, 2)))


finite = st.floats(-10.0, 10.0, allow_nan=False)


@settings(max_examples=60, deadline=None)
@given(
    start=st.lists(finite, min_size=1, max_size=7),
    shift=st.lists(finite, min_size=7, max_size=7),
    duration=st.floats(1e-3, 100.0),
    tb=st.floats(0.0, 1.0),
)
def test_properties(start: list[float], shift: list[float], duration: float, tb: float) -> None:
    a = np.array(start)
    b = a + np.array(shift[: len(a)])
    traj = Quintic(a, b, duration)
    np.testing.assert_array_equal(traj(0.0).position, a)
    np.testing.assert_array_equal(traj(duration).position, b)
    pos = traj(tb * duration).position
    # the position stays between the end points (the quintic is monotone on [0, 1])
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    assert np.all(pos >= lo - 1e-12) and np.all(pos <= hi + 1e-12)
