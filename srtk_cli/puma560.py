"""The PUMA 560 model: kinematics and rigid-body dynamics as pure functions of numbers.

Conventions (those of ``/work/shared/puma560-parameters.md`` and Corke's Robotics Toolbox):
standard Denavit-Hartenberg, link i = Rz(q_i) Tz(d_i) Tx(a_i) Rx(alpha_i); the base frame is
on the floor mounting surface (``D[0]`` includes the 26.45 in pedestal); SI units, radians;
gravity ``GRAVITY`` m/s^2 along -z of the base frame. The flange is the wrist centre (d6 = 0).

The parameter table lives here, once; it is handed to the compiled kernels of
``srtk_cli._puma560`` at import. Each function validates its arguments (shape, real dtype,
finite values) and raises ``ValueError`` naming the argument, so no result is silently NaN.
``fkine``, ``jacobian``, ``gravity``, ``inertia`` and ``rne`` accept a batch of states of
shape (N, 6) as well as one state (6,), and return a leading N axis for a batch.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from srtk_cli import _puma560 as _c

__all__ = [
    "ALPHA",
    "ARMATURE",
    "B_VISCOUS",
    "COG",
    "CONFIGS",
    "GEAR",
    "GRAVITY",
    "I_COG",
    "JM",
    "MASS",
    "QLIM",
    "QR",
    "QZ",
    "TAU_PEAK",
    "TC_NEG",
    "TC_POS",
    "A",
    "D",
    "UnreachableError",
    "accel",
    "coriolis",
    "fkine",
    "friction",
    "gravity",
    "ikine",
    "ikine_nearest",
    "inertia",
    "jacobian",
    "rne",
]

Array = NDArray[np.float64]


def _const(values: ArrayLike) -> Array:
    """A read-only float64 array of ``values``."""
    a = np.array(values, dtype=float)
    a.flags.writeable = False
    return a


_DEG = np.pi / 180.0

#: DH link offsets d_i (m); d1 = 0.67183 is the shoulder height above the mounting surface.
D = _const([0.67183, 0.0, 0.15005, 0.4318, 0.0, 0.0])
#: DH link lengths a_i (m).
A = _const([0.0, 0.4318, 0.0203, 0.0, 0.0, 0.0])
#: DH link twists alpha_i (rad).
ALPHA = _const([np.pi / 2, 0.0, -np.pi / 2, np.pi / 2, -np.pi / 2, 0.0])
#: Link masses (kg).
MASS = _const([0.0, 17.4, 4.8, 0.82, 0.34, 0.09])
#: Centre of gravity of each link in its DH link frame (m), shape (6, 3).
COG = _const(
    [
        [0.0, 0.0, 0.0],
        [-0.3638, 0.006, 0.2275],
        [-0.0203, -0.0141, 0.070],
        [0.0, 0.019, 0.0],
        [0.0, 0.0, 0.0],
        [0.0, 0.0, 0.032],
    ]
)
#: Principal inertias Ixx, Iyy, Izz of each link about its COG, link-frame axes (kg m^2), (6, 3).
I_COG = _const(
    [
        [0.0, 0.35, 0.0],
        [0.13, 0.524, 0.539],
        [0.066, 0.086, 0.0125],
        [1.8e-3, 1.3e-3, 1.8e-3],
        [0.3e-3, 0.4e-3, 0.3e-3],
        [0.15e-3, 0.15e-3, 0.04e-3],
    ]
)
#: Motor rotor inertias, motor side (kg m^2).
JM = _const([200e-6, 200e-6, 200e-6, 33e-6, 33e-6, 33e-6])
#: Gear ratios (motor angle / joint angle); negative for joints 1 and 3.
GEAR = _const([-62.6111, 107.815, -53.7063, 76.0364, 71.923, 76.686])
#: Viscous friction coefficients, motor side (N m s/rad).
B_VISCOUS = _const([1.48e-3, 0.817e-3, 1.38e-3, 71.2e-6, 82.6e-6, 36.7e-6])
#: Coulomb friction for positive joint velocity, motor side (N m).
TC_POS = _const([0.395, 0.126, 0.132, 11.2e-3, 9.26e-3, 3.96e-3])
#: Coulomb friction for negative joint velocity, motor side (N m, negative numbers).
TC_NEG = _const([-0.435, -0.071, -0.105, -16.9e-3, -14.5e-3, -10.5e-3])
#: Reflected armature inertia at the joints, JM * GEAR**2 (kg m^2).
ARMATURE = _const(JM * GEAR**2)
#: Commonly cited peak joint torques (N m), the default torque saturation.
TAU_PEAK = _const([97.6, 186.4, 89.4, 24.2, 20.1, 21.3])
#: Joint limits (rad), row 0 lower, row 1 upper (Wang & Chen 1991).
QLIM = _const(np.array([[-160, -45, -225, -110, -100, -266], [160, 225, 45, 170, 100, 266]]) * _DEG)
#: Zero angles: the 'L' shape, upper arm horizontal along +x, forearm vertical.
QZ = _const(np.zeros(6))
#: READY = [0, 90, -90, 0, 0, 0] deg: arm straight up.
QR = _const(np.array([0.0, 90.0, -90.0, 0.0, 0.0, 0.0]) * _DEG)
#: Gravitational acceleration (m/s^2), acting along -z of the base frame.
GRAVITY = 9.81
#: Order of the eight IK configurations in the rows of ``ikine``: left/right arm, elbow
#: up/down, wrist not flipped/flipped (the meaning of rtb's ``Puma560().ikine_a`` letters).
CONFIGS = ("lun", "luf", "ldn", "ldf", "run", "ruf", "rdn", "rdf")

_c.setup(
    D, A, ALPHA, MASS, COG, I_COG, ARMATURE,
    B_VISCOUS * GEAR**2, TC_POS * np.abs(GEAR), TC_NEG * np.abs(GEAR),
    QLIM, GRAVITY,
)  # fmt: skip


class UnreachableError(ValueError):
    """A pose that no configuration reaches, or reaches only outside the joint limits."""


def _real(x: ArrayLike, name: str) -> Array:
    """``x`` as a C-contiguous float64 array; ValueError naming ``name`` if not real numbers."""
    try:
        a = np.asarray(x)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be an array of real numbers: {exc}") from None
    if a.dtype.kind not in "iuf":
        raise ValueError(f"{name} must be an array of real numbers, got dtype {a.dtype}")
    return np.ascontiguousarray(a, dtype=float)


def _state(x: ArrayLike, name: str) -> Array:
    """One joint vector of shape (6,)."""
    a = _real(x, name)
    if a.shape != (6,):
        raise ValueError(f"{name} must have shape (6,), got {a.shape}")
    return a


def _states(x: ArrayLike, name: str) -> Array:
    """One joint vector (6,) or a batch (N, 6)."""
    a = _real(x, name)
    if a.ndim not in (1, 2) or a.shape[-1] != 6:
        raise ValueError(f"{name} must have shape (6,) or (N, 6), got {a.shape}")
    return a


def _like(a: Array, b: Array, name: str, ref: str) -> None:
    """Raise unless ``b`` (called ``name``) has the shape of ``a`` (called ``ref``)."""
    if b.shape != a.shape:
        raise ValueError(f"{name} must have the shape of {ref} {a.shape}, got {b.shape}")


def _pose(x: ArrayLike, name: str) -> Array:
    """One homogeneous transform of shape (4, 4) (its rigidity is checked in C)."""
    a = _real(x, name)
    if a.shape != (4, 4):
        raise ValueError(f"{name} must have shape (4, 4), got {a.shape}")
    return a


def fkine(q: ArrayLike) -> Array:
    """Pose (4, 4) of the flange (= wrist centre) in the base frame; (N, 4, 4) for a batch."""
    q = _states(q, "q")
    out = np.empty((*q.shape[:-1], 4, 4))
    _c.fkine(q, out)  # product of the DH link transforms
    return out


def jacobian(q: ArrayLike) -> Array:
    """Geometric Jacobian (6, 6) of the flange in the base frame, rows (vx, vy, vz, wx, wy, wz).

    Column i is (z_{i-1} x (o_6 - o_{i-1}), z_{i-1}), as rtb's ``jacob0``; (N, 6, 6) for a batch.
    """
    q = _states(q, "q")
    out = np.empty((*q.shape[:-1], 6, 6))
    _c.jacobian(q, out)
    return out


def ikine(T: ArrayLike) -> Array:
    """All eight analytic inverse-kinematics solutions (8, 6) of pose ``T`` (paper eq. 15).

    Rows are in the order of ``CONFIGS`` (lun, luf, ldn, ldf, run, ruf, rdn, rdf), with the
    meaning of rtb's ``Puma560().ikine_a(T, config)``; a row is all NaN where that
    configuration cannot reach ``T``. Angles are wrapped to (-pi, pi]; joint limits are not
    applied. At the wrist singularity (q5 = 0) q4 is 0 and the whole rotation goes into q6, so
    the flipped and not-flipped rows coincide. ``T`` must be a rigid transform (orthonormal
    rotation to 1e-6, last row 0 0 0 1).
    """
    T = _pose(T, "T")
    out = np.empty((8, 6))
    _c.ikine(T, out)
    return out


def ikine_nearest(T: ArrayLike, q_present: ArrayLike) -> Array:
    """The IK solution nearest ``q_present`` within the joint limits (paper eq. 16).

    Each angle of each of the eight solutions is first moved by multiples of 2 pi to its
    equivalent nearest ``q_present`` that lies within ``QLIM`` (joint 6 spans +-266 deg);
    among the solutions whose every joint has such an equivalent, the one with the smallest
    sum of absolute joint differences from ``q_present`` is returned (the first in
    ``CONFIGS`` order on a tie). Angles within 1e-9 rad outside a limit count as at the limit.
    At the wrist singularity (|q5| < 1e-10 rad) only q4 + q6 is determined; it is shared
    between q4 and q6 so as to change them least within their limits (q4 stays at
    ``q_present[3]`` where q6's limits allow).

    Raises ``UnreachableError`` if ``T`` is out of reach or reachable only outside the limits.
    """
    T = _pose(T, "T")
    q_present = _state(q_present, "q_present")
    out = np.empty(6)
    status = _c.nearest(T, q_present, out)
    if status == 0:
        return out
    xyz = ", ".join(f"{v:.4f}" for v in T[:3, 3])
    if status < 0:
        raise UnreachableError(
            f"T is out of reach: no configuration reaches the wrist centre ({xyz}) m"
        )
    raise UnreachableError(
        f"T (wrist centre ({xyz}) m) is reachable only outside the joint limits: "
        + _limit_report(ikine(T), status)
    )


def _limit_report(solutions: Array, mask: int) -> str:
    """Which joints of which configurations lie outside ``QLIM``, from the C bit mask."""
    parts = []
    for s, config in enumerate(CONFIGS):
        bad = [
            f"joint {j + 1} at {solutions[s, j] / _DEG:.1f} deg "
            f"(limits {QLIM[0, j] / _DEG:.0f}..{QLIM[1, j] / _DEG:.0f} deg)"
            for j in range(6)
            if mask >> (6 * s + j) & 1
        ]
        if bad:
            parts.append(f"{config}: " + ", ".join(bad))
    return "; ".join(parts)


def inertia(q: ArrayLike) -> Array:
    """Joint-space inertia matrix M(q) (6, 6), reflected armature ``ARMATURE`` on the diagonal.

    M = sum over links of m Jv^T Jv + Jw^T I_w Jw, + diag(JM G^2); (N, 6, 6) for a batch.
    """
    q = _states(q, "q")
    out = np.empty((*q.shape[:-1], 6, 6))
    _c.inertia(q, out)
    return out


def coriolis(q: ArrayLike, qd: ArrayLike) -> Array:
    """Centripetal and Coriolis matrix C(q, qd) (6, 6); ``C @ qd`` is their joint torque.

    The Christoffel-symbol form C_ij = sum_k Gamma_ijk qd_k (the matrix of Pinocchio's
    ``computeCoriolisMatrix``), so dM/dt - 2C is skew-symmetric: C = sum over links of
    m Jv^T dJv + Jw^T (I_w dJw + (1/2)([w]x I_w - I_w [w]x - [I_w w]x) Jw), I_w = R I R^T.
    Rotor gyroscopic terms are neglected (as rtb and Pinocchio do).
    """
    q = _state(q, "q")
    qd = _state(qd, "qd")
    out = np.empty((6, 6))
    _c.coriolis(q, qd, out)
    return out


def gravity(q: ArrayLike) -> Array:
    """Joint torque G(q) (6,) that holds the arm static against gravity (paper eq. 4).

    (N, 6) for a batch.
    """
    q = _states(q, "q")
    out = np.empty(q.shape)
    _c.gravity(q, out)
    return out


def friction(qd: ArrayLike) -> Array:
    """Joint-side friction torque (6,) acting on each joint at velocity ``qd``.

    -(B_VISCOUS GEAR^2) qd - Coulomb, Coulomb = TC_POS |GEAR| for qd > 0 and TC_NEG |GEAR|
    (negative) for qd < 0, so friction opposes motion. At qd == 0 exactly the Coulomb part is
    0: static friction (stiction) is left to the simulator.
    """
    qd = _state(qd, "qd")
    out = np.empty(6)
    _c.friction(qd, out)
    return out


def rne(q: ArrayLike, qd: ArrayLike, qdd: ArrayLike) -> Array:
    """Inverse dynamics M qdd + C qd + G (6,) by recursive Newton-Euler, without friction.

    Armature inertia is included; (N, 6) for a batch (q, qd, qdd all of shape (N, 6)).
    """
    q = _states(q, "q")
    qd = _states(qd, "qd")
    qdd = _states(qdd, "qdd")
    _like(q, qd, "qd", "q")
    _like(q, qdd, "qdd", "q")
    out = np.empty(q.shape)
    _c.rne(q, qd, qdd, out)
    return out


def accel(q: ArrayLike, qd: ArrayLike, tau: ArrayLike) -> Array:
    """Forward dynamics: joint acceleration (6,) under joint torque ``tau``.

    Paper eq. 32 plus friction: M^-1 (tau + friction(qd) - C qd - G), solved by Cholesky.
    """
    q = _state(q, "q")
    qd = _state(qd, "qd")
    tau = _state(tau, "tau")
    out = np.empty(6)
    _c.accel(q, qd, tau, out)
    return out
