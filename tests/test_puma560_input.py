"""Bad input to the PUMA 560 model raises a clear ValueError naming the argument."""

from __future__ import annotations

import re
from collections.abc import Callable

import numpy as np
import pytest

from srtk_cli import puma560 as model

Q = np.array([0.1, 0.7, -2.0, 0.3, 0.4, 0.5])
T = model.fkine(Q)

# (function, its arguments in order, names of those arguments)
CALLS: list[tuple[Callable[..., np.ndarray], tuple[object, ...], tuple[str, ...]]] = [
    (model.fkine, (Q,), ("q",)),
    (model.jacobian, (Q,), ("q",)),
    (model.gravity, (Q,), ("q",)),
    (model.inertia, (Q,), ("q",)),
    (model.coriolis, (Q, Q), ("q", "qd")),
    (model.friction, (Q,), ("qd",)),
    (model.rne, (Q, Q, Q), ("q", "qd", "qdd")),
    (model.accel, (Q, Q, Q), ("q", "qd", "tau")),
    (model.ikine, (T,), ("T",)),
    (model.ikine_nearest, (T, Q), ("T", "q_present")),
]
CASES = [
    pytest.param(fn, args, k, name, id=f"{fn.__name__}-{name}")
    for fn, args, names in CALLS
    for k, name in enumerate(names)
]


def replaced(args: tuple[object, ...], k: int, value: object) -> tuple[object, ...]:
    """``args`` with argument ``k`` replaced by ``value``."""
    return (*args[:k], value, *args[k + 1 :])


def names_argument(name: str) -> str:
    """A pattern matching a message that names argument ``name`` as a word."""
    return rf"(^|\W){re.escape(name)}\W"


@pytest.mark.parametrize(("fn", "args", "k", "name"), CASES)
@pytest.mark.parametrize("bad", [np.zeros(5), np.zeros(7), np.zeros((6, 1)), np.float64(1.0)])
def test_wrong_shape(fn, args, k, name, bad) -> None:
    """A vector of the wrong length or rank is refused, naming the argument."""
    with pytest.raises(ValueError, match=names_argument(name)) as info:
        fn(*replaced(args, k, bad))
    assert "shape" in str(info.value)


@pytest.mark.parametrize(("fn", "args", "k", "name"), CASES)
@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
def test_not_finite(fn, args, k, name, value) -> None:
    """NaN or infinity anywhere in an argument is refused, naming it."""
    bad = np.array(args[k], dtype=float)
    bad.flat[2] = value
    with pytest.raises(ValueError, match=names_argument(name)) as info:
        fn(*replaced(args, k, bad))
    assert "finite" in str(info.value)


@pytest.mark.parametrize(("fn", "args", "k", "name"), CASES)
@pytest.mark.parametrize(
    "bad",
    [["a"] * 6, "abcdef", None, [1, 2, [3, 4]], Q.astype(complex), [object()] * 6],
    ids=["strings", "string", "None", "ragged", "complex", "objects"],
)
def test_not_real_numbers(fn, args, k, name, bad) -> None:
    """Strings, None, ragged lists, complex and object arrays are refused, naming the argument."""
    with pytest.raises(ValueError, match=names_argument(name)):
        fn(*replaced(args, k, bad))


@pytest.mark.parametrize(
    "fn", [model.coriolis, model.friction, model.accel], ids=lambda f: f.__name__
)
def test_batch_refused_where_not_offered(fn) -> None:
    """coriolis, friction and accel take one state only."""
    n_args = {model.coriolis: 2, model.friction: 1, model.accel: 3}[fn]
    with pytest.raises(ValueError, match=r"shape \(6,\)"):
        fn(*([np.zeros((3, 6))] * n_args))


@pytest.mark.parametrize(
    "fn", [model.fkine, model.jacobian, model.gravity, model.inertia], ids=lambda f: f.__name__
)
def test_batch_of_wrong_width_or_rank(fn) -> None:
    """A batch must be (N, 6): (N, 5) and (2, 3, 6) are refused."""
    for bad in (np.zeros((3, 5)), np.zeros((2, 3, 6))):
        with pytest.raises(ValueError, match=r"q must have shape \(6,\) or \(N, 6\)"):
            fn(bad)


def test_rne_batch_shapes_must_agree() -> None:
    """qd and qdd must have q's shape."""
    q = np.zeros((3, 6))
    with pytest.raises(ValueError, match=names_argument("qd")):
        model.rne(q, np.zeros((2, 6)), q)
    with pytest.raises(ValueError, match=names_argument("qdd")):
        model.rne(q, q, np.zeros(6))


@pytest.mark.parametrize("fn", [model.ikine, lambda t: model.ikine_nearest(t, Q)])
@pytest.mark.parametrize(
    "bad",
    [np.zeros((3, 4)), np.zeros((4, 4, 1)), np.eye(3), np.zeros(16)],
    ids=["3x4", "4x4x1", "3x3", "flat"],
)
def test_pose_must_be_4x4(fn, bad) -> None:
    """T must be a (4, 4) array."""
    with pytest.raises(ValueError, match=r"T must have shape \(4, 4\)"):
        fn(bad)


def scaled() -> np.ndarray:
    """T with its rotation scaled by 1.01."""
    bad = T.copy()
    bad[:3, :3] *= 1.01
    return bad


def reflected() -> np.ndarray:
    """T with one axis mirrored (det -1)."""
    bad = T.copy()
    bad[:3, 0] *= -1
    return bad


def bottom_row() -> np.ndarray:
    """T with a perspective row."""
    bad = T.copy()
    bad[3, 0] = 0.1
    return bad


@pytest.mark.parametrize("fn", [model.ikine, lambda t: model.ikine_nearest(t, Q)])
@pytest.mark.parametrize("make", [scaled, reflected, bottom_row], ids=lambda f: f.__name__)
def test_pose_must_be_rigid(fn, make) -> None:
    """A 4x4 that is not a rigid transform is refused rather than solved into garbage."""
    with pytest.raises(ValueError, match=r"T must be a homogeneous transform"):
        fn(make())


def test_overflow_is_an_error_not_nan() -> None:
    """Finite but absurd velocities overflow: refused, never a silent inf/NaN."""
    with pytest.raises(ValueError, match="overflow"):
        model.rne(Q, np.full(6, 1e200), Q)
    with pytest.raises(ValueError, match="overflow"):
        model.accel(Q, np.full(6, 1e200), Q)


def test_out_of_reach() -> None:
    """A wrist centre 2 m away is out of reach: UnreachableError, a ValueError, says so."""
    far = T.copy()
    far[:3, 3] = (2.0, 0.5, 1.0)
    assert np.isnan(model.ikine(far)).all()
    with pytest.raises(model.UnreachableError, match="out of reach"):
        model.ikine_nearest(far, Q)
    assert issubclass(model.UnreachableError, ValueError)


def test_reachable_only_outside_the_limits() -> None:
    """q5 = 149 deg (limits +-100): every configuration needs |q5| > 100 deg or another joint
    outside its limits; the message names the joints and their limits."""
    pose = model.fkine([0.0, 0.0, 0.0, 0.0, 2.6, 0.0])
    assert np.isfinite(model.ikine(pose)).all()
    with pytest.raises(model.UnreachableError, match="only outside the joint limits") as info:
        model.ikine_nearest(pose, Q)
    message = str(info.value)
    assert "joint 5 at 149.0 deg (limits -100..100 deg)" in message
    assert "out of reach" not in message


@pytest.mark.parametrize(
    "name",
    ["QLIM", "QZ", "QR", "D", "A", "ALPHA", "MASS", "COG", "I_COG", "JM", "GEAR", "B_VISCOUS",
     "TC_POS", "TC_NEG", "ARMATURE", "TAU_PEAK"],
)  # fmt: skip
def test_constants_are_read_only(name: str) -> None:
    """The parameter arrays cannot be changed by accident."""
    with pytest.raises(ValueError, match="read-only"):
        getattr(model, name)[0] = 1.0
