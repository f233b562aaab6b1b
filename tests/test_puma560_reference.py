"""srtk's PUMA 560 model against the independent reference fixtures.

The fixtures (``tests/fixtures/puma560_reference.npz``, provenance in the ``.json`` beside it)
were made by ``tools/make_reference.py`` from roboticstoolbox-python (kinematics) and Pinocchio
(dynamics), cross-checked against each other; neither library is needed here. Each per-state
test is parametrised by the fixture's state index, so a failure names the state.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from srtk_cli import puma560 as model

FIXTURE = Path(__file__).parent / "fixtures" / "puma560_reference.npz"
with np.load(FIXTURE) as _npz:
    REF = {name: _npz[name] for name in _npz.files}

N_STATES = len(REF["q"])
STATES = pytest.mark.parametrize("k", range(N_STATES), ids=lambda k: f"state{k}")
CONFIGS = ("lun", "luf", "ldn", "ldf", "run", "ruf", "rdn", "rdf")

ABS_TOL = 1e-9
INERTIA_REL_TOL = 1e-9
# accel solves M qdd = tau + friction - C qd - G. Over the fixture cond(M) <= 32 and
# ||M^-1||_2 <= 5.9, so round-off alone is ~cond(M) eps |qdd| ~ 4e-14: 1e-9 is honest, and
# it asks the model's torques to be consistent to ~1.7e-10 N m.
ACCEL_TOL = 1e-9


def angle_error(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """|a - b| modulo 2 pi, elementwise, in [0, pi]."""
    return np.abs(np.mod(a - b + np.pi, 2 * np.pi) - np.pi)


def assert_batch_close(
    name: str, ours: np.ndarray, ref: np.ndarray, tol: float | np.ndarray = ABS_TOL
) -> None:
    """Assert a batch result equals the fixture to ``tol`` (scalar or per state), naming the
    failing state indices."""
    assert ours.shape == ref.shape, f"{name}: shape {ours.shape} != {ref.shape}"
    err = np.abs(ours - ref).reshape(len(ref), -1).max(axis=1)
    bad = np.flatnonzero(~(err <= tol))
    assert bad.size == 0, f"{name}: states {bad.tolist()} differ, max |diff| {err.max():.3g}"


def test_fixture_configuration_order() -> None:
    """The fixture's IK axis is in the order the model promises."""
    assert tuple(REF["configs"]) == CONFIGS


@STATES
def test_fkine(k: int) -> None:
    """Flange pose equals rtb's fkine."""
    T = model.fkine(REF["q"][k])
    np.testing.assert_allclose(T, REF["fkine"][k], rtol=0, atol=ABS_TOL)


@STATES
def test_jacobian(k: int) -> None:
    """Geometric Jacobian equals rtb's jacob0."""
    J = model.jacobian(REF["q"][k])
    np.testing.assert_allclose(J, REF["jacob0"][k], rtol=0, atol=ABS_TOL)


@STATES
def test_ikine(k: int) -> None:
    """All eight analytic solutions equal rtb's ikine_a, row by row, angles modulo 2 pi."""
    ours = model.ikine(REF["fkine"][k])
    ref = REF["ikine"][k]
    assert ours.shape == (8, 6)
    ours_nan, ref_nan = np.isnan(ours).all(axis=1), np.isnan(ref).all(axis=1)
    np.testing.assert_array_equal(ours_nan, ref_nan, err_msg="NaN rows differ")
    assert not np.isnan(ours[~ours_nan]).any(), "a solution row is partly NaN"
    finite = ours[~ours_nan]
    assert np.all((finite > -np.pi) & (finite <= np.pi)), "angles not wrapped to (-pi, pi]"
    for c, config in enumerate(CONFIGS):
        if not ref_nan[c]:
            err = angle_error(ours[c], ref[c]).max()
            assert err <= ABS_TOL, f"{config}: max angle error {err:.3g} rad"


@pytest.mark.parametrize(
    "position",
    [(2.0, 0.5, 1.0), (0.0, 0.0, 1.0), (0.05, -0.05, 0.6)],
    ids=["beyond-reach", "on-waist-axis", "inside-shoulder-offset"],
)
def test_ikine_unreachable_is_all_nan(position: tuple[float, float, float]) -> None:
    """A wrist centre out of reach, or closer to the waist axis than d3, has no solution."""
    T = REF["fkine"][0].copy()
    T[:3, 3] = position
    ours = model.ikine(T)
    assert ours.shape == (8, 6)
    assert np.isnan(ours).all()


@STATES
def test_inertia(k: int) -> None:
    """Joint-space inertia (armature included) equals Pinocchio's crba, 1e-9 relative."""
    M = model.inertia(REF["q"][k])
    ref = REF["M"][k]
    np.testing.assert_allclose(M, ref, rtol=0, atol=INERTIA_REL_TOL * np.abs(ref).max())


@STATES
def test_gravity(k: int) -> None:
    """Gravity torque equals Pinocchio's computeGeneralizedGravity."""
    np.testing.assert_allclose(model.gravity(REF["q"][k]), REF["G"][k], rtol=0, atol=ABS_TOL)


@STATES
def test_coriolis(k: int) -> None:
    """C(q, qd) @ qd equals Pinocchio's nonLinearEffects - G."""
    C = model.coriolis(REF["q"][k], REF["qd"][k])
    assert C.shape == (6, 6)
    np.testing.assert_allclose(C @ REF["qd"][k], REF["Cqd"][k], rtol=0, atol=ABS_TOL)


@STATES
def test_rne(k: int) -> None:
    """Inverse dynamics (no friction) equals Pinocchio's rnea."""
    tau = model.rne(REF["q"][k], REF["qd"][k], REF["qdd"][k])
    np.testing.assert_allclose(tau, REF["rnea"][k], rtol=0, atol=ABS_TOL)


@STATES
def test_friction(k: int) -> None:
    """Joint friction equals rtb's Link.friction (viscous B G^2, Coulomb Tc |G|)."""
    np.testing.assert_allclose(
        model.friction(REF["qd"][k]), REF["friction"][k], rtol=0, atol=ABS_TOL
    )


@STATES
def test_accel(k: int) -> None:
    """Forward dynamics inverts the reference inverse dynamics: friction cancels out."""
    q, qd = REF["q"][k], REF["qd"][k]
    tau = REF["rnea"][k] - model.friction(qd)
    np.testing.assert_allclose(model.accel(q, qd, tau), REF["qdd"][k], rtol=0, atol=ACCEL_TOL)


def test_batch_fkine() -> None:
    """fkine of an (N, 6) batch gives (N, 4, 4) equal to the fixture."""
    assert_batch_close("fkine", model.fkine(REF["q"]), REF["fkine"])


def test_batch_jacobian() -> None:
    """jacobian of an (N, 6) batch gives (N, 6, 6) equal to the fixture."""
    assert_batch_close("jacobian", model.jacobian(REF["q"]), REF["jacob0"])


def test_batch_gravity() -> None:
    """gravity of an (N, 6) batch gives (N, 6) equal to the fixture."""
    assert_batch_close("gravity", model.gravity(REF["q"]), REF["G"])


def test_batch_inertia() -> None:
    """inertia of an (N, 6) batch gives (N, 6, 6) equal to the fixture, 1e-9 relative."""
    tol = INERTIA_REL_TOL * np.abs(REF["M"]).max(axis=(1, 2))
    assert_batch_close("inertia", model.inertia(REF["q"]), REF["M"], tol)


def test_batch_rne() -> None:
    """rne of (N, 6) batches gives (N, 6) equal to the fixture."""
    assert_batch_close("rne", model.rne(REF["q"], REF["qd"], REF["qdd"]), REF["rnea"])
