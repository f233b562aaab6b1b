"""Properties of the PUMA 560 model that hold without any reference implementation.

Expected values come from closed forms (the arm's geometry written out by hand here), from
the published figures and actuator table of ``/work/shared/puma560-parameters.md`` (typed in
below at their printed precision), or from identities between the model's functions
(inverse vs forward dynamics, Christoffel symbols of M, skew-symmetry of dM/dt - 2C).
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from srtk_cli import puma560 as model

SETTINGS = settings(max_examples=40, deadline=None)

# Geometry from the parameter file's DH table (m).
D1, A2, D3, A3, D4 = 0.67183, 0.4318, 0.15005, 0.0203, 0.4318


def vectors(lo: np.ndarray, hi: np.ndarray) -> st.SearchStrategy[np.ndarray]:
    """Six floats, element i in [lo[i], hi[i]]."""
    return st.tuples(*(st.floats(float(a), float(b)) for a, b in zip(lo, hi, strict=True))).map(
        np.array
    )


ANGLES = vectors(*model.QLIM)
VELOCITIES = vectors(np.full(6, -3.0), np.full(6, 3.0))
TORQUES = vectors(-model.TAU_PEAK, model.TAU_PEAK)


def in_plane(q: np.ndarray) -> tuple[float, float, float, float]:
    """Wrist centre (h, z) and elbow (he, ze) in the arm's plane, from the shoulder, by hand.

    h is along the x axis of link frame 1 (horizontal, at angle q1), z vertical.
    """
    c2, s2 = np.cos(q[1]), np.sin(q[1])
    c23, s23 = np.cos(q[1] + q[2]), np.sin(q[1] + q[2])
    h = A2 * c2 + A3 * c23 - D4 * s23
    z = A2 * s2 + A3 * s23 + D4 * c23
    return h, z, A2 * c2, A2 * s2


def wrist_centre(q: np.ndarray) -> np.ndarray:
    """Wrist centre in the base frame, by hand (lateral offset D3 along z of link frame 1)."""
    h, z, _, _ = in_plane(q)
    c1, s1 = np.cos(q[0]), np.sin(q[0])
    return np.array([h * c1 + D3 * s1, h * s1 - D3 * c1, D1 + z])


def config_of(q: np.ndarray) -> str:
    """Configuration letters of q from its geometry (the meaning of rtb's ikine_a letters).

    r/l: wrist centre in front of / behind the shoulder in the arm's plane; u/d: elbow above or
    below the shoulder-wrist line; n/f: q5 < 0 not flipped, q5 > 0 flipped.
    """
    h, z, he, ze = in_plane(q)
    arm = "r" if h > 0 else "l"
    elbow = "u" if np.sign(h) * (h * ze - z * he) > 0 else "d"
    return arm + elbow + ("f" if q[4] > 0 else "n")


def far_from_singularities(q: np.ndarray) -> bool:
    """Margins from the wrist (q5), shoulder (wrist on the waist axis) and elbow singularity.

    The shoulder-wrist distance depends on q3 alone and is stationary where
    a3 sin q3 + d4 cos q3 = 0, i.e. q3 = atan2(-d4, a3) (mod pi): the stretched/folded elbow.
    """
    h, _, _, _ = in_plane(q)
    elbow = np.sin(q[2] - np.arctan2(-D4, A3))
    return bool(abs(np.sin(q[4])) > 0.1 and abs(h) > 0.05 and abs(elbow) > 0.1)


def angle_error(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """|a - b| modulo 2 pi, elementwise."""
    return np.abs(np.mod(a - b + np.pi, 2 * np.pi) - np.pi)


def link_frame(q: np.ndarray, i: int) -> np.ndarray:
    """DH frame i + 1 (0-based link i) written out from the table, independently of fkine."""
    T = np.eye(4)
    for j in range(i + 1):
        ct, st = np.cos(q[j]), np.sin(q[j])
        ca, sa = np.cos(model.ALPHA[j]), np.sin(model.ALPHA[j])
        A = np.array(
            [
                [ct, -st * ca, st * sa, model.A[j] * ct],
                [st, ct * ca, -ct * sa, model.A[j] * st],
                [0.0, sa, ca, model.D[j]],
                [0.0, 0.0, 0.0, 1.0],
            ]
        )
        T = T @ A
    return T



# ---------------------------------------------------------------- kinematics


@SETTINGS
@given(ANGLES)
def test_fkine_position_is_the_hand_computed_wrist_centre(q: np.ndarray) -> None:
    """The flange origin equals the wrist centre written out from the DH geometry."""
    T = model.fkine(q)
    np.testing.assert_allclose(T[:3, 3], wrist_centre(q), rtol=0, atol=1e-12)
    np.testing.assert_allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), rtol=0, atol=1e-12)
    np.testing.assert_array_equal(T[3], [0, 0, 0, 1])


@pytest.mark.parametrize(
    ("q", "xyz"),
    [(model.QZ, (0.4521, -0.1500, 1.1036)), (model.QR, (0.0203, -0.1500, 1.5354))],
    ids=["qz", "qr"],
)
def test_fkine_published_figures(q: np.ndarray, xyz: tuple[float, float, float]) -> None:
    """The parameter file's FK figures, to their printed precision."""
    np.testing.assert_allclose(model.fkine(q)[:3, 3], xyz, rtol=0, atol=0.5e-4)


@SETTINGS
@given(ANGLES)
def test_jacobian_is_the_derivative_of_fkine(q: np.ndarray) -> None:
    """Linear rows: d(position)/dq; angular rows: the rotation's derivative (central FD)."""
    J = model.jacobian(q)
    h = 1e-6
    for j in range(6):
        dq = np.zeros(6)
        dq[j] = h
        Tp, Tm = model.fkine(q + dq), model.fkine(q - dq)
        np.testing.assert_allclose(J[:3, j], (Tp[:3, 3] - Tm[:3, 3]) / (2 * h), atol=1e-8)
        W = (Tp[:3, :3] - Tm[:3, :3]) / (2 * h) @ model.fkine(q)[:3, :3].T  # [w]x
        np.testing.assert_allclose(J[3:, j], [W[2, 1], W[0, 2], W[1, 0]], atol=1e-8)


@SETTINGS
@given(ANGLES)
def test_every_ikine_solution_reaches_the_pose(q: np.ndarray) -> None:
    """fkine of every finite row equals T; rows are all-finite or all-NaN, wrapped."""
    T = model.fkine(q)
    sols = model.ikine(T)
    assert sols.shape == (8, 6)
    finite = np.isfinite(sols).all(axis=1)
    assert np.array_equal(finite, ~np.isnan(sols).all(axis=1)), "a row is partly NaN"
    assert finite.any(), "the pose of a valid q has no solution"
    assert np.all((sols[finite] > -np.pi) & (sols[finite] <= np.pi))
    for row in sols[finite]:
        np.testing.assert_allclose(model.fkine(row), T, rtol=0, atol=1e-9)


@SETTINGS
@given(ANGLES)
def test_ikine_rows_are_in_configuration_order(q: np.ndarray) -> None:
    """The row that reproduces q is the one named by q's geometric configuration."""
    assume(far_from_singularities(q))
    sols = model.ikine(model.fkine(q))
    row = model.CONFIGS.index(config_of(q))
    assert angle_error(sols[row], q).max() < 1e-9
    assert [config_of(s) for s in sols] == list(model.CONFIGS)


@SETTINGS
@given(ANGLES)
def test_ikine_nearest_returns_the_present_angles(q: np.ndarray) -> None:
    """Eq. 16 with q_present = q gives q back, joint 6 beyond +-180 deg included."""
    assume(far_from_singularities(q))
    np.testing.assert_allclose(model.ikine_nearest(model.fkine(q), q), q, rtol=0, atol=1e-9)


@SETTINGS
@given(ANGLES, ANGLES)
def test_ikine_nearest_is_within_limits_and_reaches_the_pose(q: np.ndarray, qp: np.ndarray) -> None:
    """From any present angles, the choice reaches T, lies within QLIM, and is no farther
    (sum of |differences|) than q itself, which is one candidate. (Excluded: the band
    1e-10 < |q5| < 1e-6 where q4 and q6 are too ill-conditioned to compare to 1e-9.)"""
    assume(q[4] == 0 or abs(q[4]) > 1e-6)
    T = model.fkine(q)
    best = model.ikine_nearest(T, qp)
    np.testing.assert_allclose(model.fkine(best), T, rtol=0, atol=1e-9)
    assert np.all((best >= model.QLIM[0]) & (best <= model.QLIM[1]))
    assert np.abs(best - qp).sum() <= np.abs(q - qp).sum() + 1e-9


@pytest.mark.parametrize("q5", [0.0, 1e-15, -1e-13, 1e-10])
def test_wrist_singular_pose_gives_valid_solutions(q5: float) -> None:
    """At (and next to) q5 = 0 every row is finite and reaches T; nearest picks one too."""
    q = np.array([0.3, 0.5, -1.0, 0.7, q5, 0.4])
    T = model.fkine(q)
    sols = model.ikine(T)
    assert np.isfinite(sols).all()
    for row in sols:
        np.testing.assert_allclose(model.fkine(row), T, rtol=0, atol=1e-9)
    best = model.ikine_nearest(T, q)
    np.testing.assert_allclose(model.fkine(best), T, rtol=0, atol=1e-9)
    assert abs(best[4]) < 1e-9
    assert angle_error(best[3] + best[5], q[3] + q[5]) < 1e-9


def test_wrist_singular_nearest_shares_q4_q6_within_limits() -> None:
    """q5 = 0, q4 + q6 = 5 rad, present q4 = 0, q6 = 2: keeping q4 would need q6 = 5 rad
    (beyond 266 deg) or q6 = 5 - 2 pi (cost 3.28); the least change is q6 at its limit and
    q4 = 5 - 266 deg (cost 3)."""
    T = model.fkine([0.0, 0.0, 0.0, 1.0, 0.0, 4.0])
    best = model.ikine_nearest(T, [0.0, 0.0, 0.0, 0.0, 0.0, 2.0])
    hi6 = np.deg2rad(266.0)
    np.testing.assert_allclose(best, [0.0, 0.0, 0.0, 5.0 - hi6, 0.0, hi6], rtol=0, atol=1e-9)


def test_wrist_singular_pose_puts_the_rotation_into_q6() -> None:
    """Exactly singular: q4 = 0 and q6 carries q4 + q6 of the arm configuration that made T."""
    q = np.array([0.3, 0.5, -1.0, 0.7, 0.0, 0.4])
    sols = model.ikine(model.fkine(q))
    for row in sols[model.CONFIGS.index("rdn") : model.CONFIGS.index("rdf") + 1]:
        np.testing.assert_allclose(row, [0.3, 0.5, -1.0, 0.0, 0.0, 1.1], rtol=0, atol=1e-12)


# ---------------------------------------------------------------- dynamics


def test_gravity_published_figure() -> None:
    """The parameter file's gravity figure, to its printed precision; joints 1 and 6 are 0
    exactly in physics (vertical waist axis; link 6's COG on its own axis)."""
    g = model.gravity([0.1, 0.7, -2.0, 0.3, 0.4, 0.5])
    expected = [0.0, 36.333, 8.514, -0.00313, 0.0210, 0.0]
    tol = [1e-12, 0.5e-3, 0.5e-3, 0.5e-5, 0.5e-4, 1e-12]
    assert np.all(np.abs(g - expected) <= tol), g


@SETTINGS
@given(ANGLES)
def test_gravity_is_the_gradient_of_potential_energy(q: np.ndarray) -> None:
    """G = dV/dq with V = sum m g z_cog, by central differences of fkine-built COGs."""

    def potential(x: np.ndarray) -> float:
        v = 0.0
        for i in range(6):
            T = link_frame(x, i)
            v += model.MASS[i] * model.GRAVITY * (T[:3, :3] @ model.COG[i] + T[:3, 3])[2]
        return v

    h = 1e-6
    grad = [
        (potential(q + h * e) - potential(q - h * e)) / (2 * h) for e in np.eye(6)
    ]
    np.testing.assert_allclose(model.gravity(q), grad, rtol=0, atol=1e-6)


@SETTINGS
@given(ANGLES)
def test_inertia_symmetric_positive_definite(q: np.ndarray) -> None:
    """M is symmetric, positive definite, and M - diag(armature) (the links) is PSD."""
    M = model.inertia(q)
    np.testing.assert_array_equal(M, M.T)
    assert np.linalg.eigvalsh(M).min() > 0.1  # armature alone gives >= 0.17 kg m^2
    assert np.linalg.eigvalsh(M - np.diag(model.ARMATURE)).min() > -1e-12


@SETTINGS
@given(ANGLES, VELOCITIES)
def test_inertia_gives_kinetic_energy(q: np.ndarray, qd: np.ndarray) -> None:
    """qd^T M qd / 2 equals the links' kinetic energy summed by hand from FD body velocities."""
    h = 1e-6
    energy = 0.5 * float(model.ARMATURE @ qd**2)
    for i in range(6):
        Tp, Tm, T = link_frame(q + h * qd, i), link_frame(q - h * qd, i), link_frame(q, i)
        c_dot = ((Tp[:3, :3] - Tm[:3, :3]) @ model.COG[i] + Tp[:3, 3] - Tm[:3, 3]) / (2 * h)
        W = (Tp[:3, :3] - Tm[:3, :3]) / (2 * h) @ T[:3, :3].T
        w_body = T[:3, :3].T @ np.array([W[2, 1], W[0, 2], W[1, 0]])
        energy += 0.5 * model.MASS[i] * c_dot @ c_dot + 0.5 * w_body @ (model.I_COG[i] * w_body)
    assert abs(0.5 * qd @ model.inertia(q) @ qd - energy) <= 1e-6 * (1 + energy)


@SETTINGS
@given(ANGLES, VELOCITIES, TORQUES)
def test_accel_inverts_rne(q: np.ndarray, qd: np.ndarray, tau: np.ndarray) -> None:
    """rne(q, qd, accel(q, qd, tau)) - friction(qd) == tau."""
    qdd = model.accel(q, qd, tau)
    np.testing.assert_allclose(model.rne(q, qd, qdd) - model.friction(qd), tau, atol=1e-9)


@SETTINGS
@given(ANGLES, VELOCITIES, VELOCITIES)
def test_rne_is_m_qdd_plus_c_qd_plus_g(q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> None:
    """The Newton-Euler recursion agrees with the matrices M, C and G."""
    expected = model.inertia(q) @ qdd + model.coriolis(q, qd) @ qd + model.gravity(q)
    np.testing.assert_allclose(model.rne(q, qd, qdd), expected, rtol=0, atol=1e-9)


def fd_inertia(q: np.ndarray, h: float = 1e-6) -> np.ndarray:
    """dM[k] = dM/dq_k by central differences."""
    return np.array([(model.inertia(q + h * e) - model.inertia(q - h * e)) / (2 * h)
                     for e in np.eye(6)])  # fmt: skip


@SETTINGS
@given(ANGLES, VELOCITIES)
def test_coriolis_is_the_christoffel_matrix(q: np.ndarray, qd: np.ndarray) -> None:
    """C_ij = sum_k (dM_ij/dq_k + dM_ik/dq_j - dM_jk/dq_i) qd_k / 2, dM by differences."""
    dM = fd_inertia(q)  # dM[k, i, j] = dM_ij / dq_k
    christoffel = 0.5 * (
        np.einsum("kij,k->ij", dM, qd) + np.einsum("jik,k->ij", dM, qd)
        - np.einsum("ijk,k->ij", dM, qd)
    )  # fmt: skip
    np.testing.assert_allclose(model.coriolis(q, qd), christoffel, rtol=0, atol=1e-6)


@SETTINGS
@given(ANGLES, VELOCITIES)
def test_mdot_minus_2c_is_skew_symmetric(q: np.ndarray, qd: np.ndarray) -> None:
    """dM/dt - 2C is skew-symmetric (dM/dt by central differences of M along qd)."""
    h = 1e-6
    m_dot = (model.inertia(q + h * qd) - model.inertia(q - h * qd)) / (2 * h)
    S = m_dot - 2 * model.coriolis(q, qd)
    np.testing.assert_allclose(S + S.T, 0, atol=1e-6)


@pytest.mark.parametrize(
    "qd",
    [
        np.array([1.0, 1.0, 1.0, 1.0, 1.0, 1.0]),
        np.array([-1.0, -1.0, -1.0, -1.0, -1.0, -1.0]),
        np.array([0.5, -2.0, 3.0, -0.1, 0.0, 1e-12]),
    ],
    ids=["positive", "negative", "mixed"],
)
def test_friction_from_the_actuator_table(qd: np.ndarray) -> None:
    """-(B G^2) qd - Tc(sign qd) |G|, typed in from the parameter file; 0 Coulomb at qd = 0."""
    G = np.array([-62.6111, 107.815, -53.7063, 76.0364, 71.923, 76.686])
    B = np.array([1.48e-3, 0.817e-3, 1.38e-3, 71.2e-6, 82.6e-6, 36.7e-6])
    tc_pos = np.array([0.395, 0.126, 0.132, 11.2e-3, 9.26e-3, 3.96e-3])
    tc_neg = np.array([-0.435, -0.071, -0.105, -16.9e-3, -14.5e-3, -10.5e-3])
    coulomb = np.select([qd > 0, qd < 0], [tc_pos, tc_neg], 0.0) * np.abs(G)
    f = model.friction(qd)
    np.testing.assert_allclose(f, -B * G**2 * qd - coulomb, rtol=1e-12, atol=0)
    assert np.all(np.sign(f) == -np.sign(qd))


def test_friction_joint1_by_hand() -> None:
    """Joint 1 at +1 rad/s: 1.48e-3 * 62.6111^2 + 0.395 * 62.6111 = 30.533 N m, opposing."""
    assert model.friction([1.0, 0, 0, 0, 0, 0])[0] == pytest.approx(-30.5332, abs=1e-4)


# ---------------------------------------------------------------- batch forms


RNG = np.random.default_rng(560)
BATCH_Q = RNG.uniform(*model.QLIM, (7, 6))
BATCH_QD = RNG.uniform(-2, 2, (7, 6))
BATCH_QDD = RNG.uniform(-5, 5, (7, 6))


@pytest.mark.parametrize("name", ["fkine", "jacobian", "gravity", "inertia"])
def test_batch_equals_stacked_single_calls(name: str) -> None:
    """An (N, 6) batch gives the N single results stacked, bit for bit."""
    fn = getattr(model, name)
    np.testing.assert_array_equal(fn(BATCH_Q), np.stack([fn(q) for q in BATCH_Q]))


def test_batch_rne_equals_stacked_single_calls() -> None:
    """rne of (N, 6) batches gives the N single results stacked, bit for bit."""
    singles = [model.rne(*s) for s in zip(BATCH_Q, BATCH_QD, BATCH_QDD, strict=True)]
    np.testing.assert_array_equal(model.rne(BATCH_Q, BATCH_QD, BATCH_QDD), np.stack(singles))


@pytest.mark.parametrize(("name", "shape"), [("fkine", (0, 4, 4)), ("gravity", (0, 6))])
def test_empty_batch(name: str, shape: tuple[int, ...]) -> None:
    """A batch of no states gives an empty result of the right shape."""
    assert getattr(model, name)(np.empty((0, 6))).shape == shape


def test_non_contiguous_and_list_inputs() -> None:
    """Array-likes and strided views give the same result as a contiguous array."""
    q = np.array([0.1, 0.7, -2.0, 0.3, 0.4, 0.5])
    strided = np.zeros((6, 2))
    strided[:, 0] = q
    np.testing.assert_array_equal(model.gravity(list(q)), model.gravity(q))
    np.testing.assert_array_equal(model.gravity(strided[:, 0]), model.gravity(q))
    np.testing.assert_array_equal(model.fkine(q.astype(np.float32)),
                                  model.fkine(q.astype(np.float32).astype(float)))  # fmt: skip
