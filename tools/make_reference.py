"""Make the PUMA 560 reference fixtures from two independent implementations.

Run from the repository root::

    python tools/make_reference.py

It writes ``tests/fixtures/puma560_reference.npz`` (the arrays) and
``tests/fixtures/puma560_reference.json`` (their provenance). Only numpy,
roboticstoolbox-python (``rtb.models.DH.Puma560()``) and Pinocchio are used, never srtk's own
model: kinematics come from rtb, dynamics from a Pinocchio model built joint by joint from the
literal parameter table below (copied from ``/work/shared/puma560-parameters.md``). The two
libraries are cross-checked against each other and against the parameter file's sanity figures;
the script aborts (``ReferenceMismatchError``) if they disagree, so a fixture is never written from
references that do not agree.
"""

from __future__ import annotations

import datetime as dt
import json
import platform
from importlib import metadata
from pathlib import Path

import numpy as np
import pinocchio as pin
import roboticstoolbox as rtb

ROOT = Path(__file__).resolve().parent.parent
FIXTURES = ROOT / "tests" / "fixtures"
NPZ_PATH = FIXTURES / "puma560_reference.npz"
JSON_PATH = FIXTURES / "puma560_reference.json"

SEED = 20240560
N_STATES = 64
QD_MAX = 2.0  # rad/s, qd uniform in +-QD_MAX
QDD_MAX = 5.0  # rad/s^2, qdd uniform in +-QDD_MAX
CONFIGS = ("lun", "luf", "ldn", "ldf", "run", "ruf", "rdn", "rdf")

# Margins from the three singularities of the arm, so that the eight analytic IK solutions are
# well separated and well conditioned (near a singularity pairs of solutions merge and the wrist
# angles q4, q6 become arbitrary, which would make an angle-by-angle comparison meaningless).
WRIST_MARGIN = 0.1  # |sin q5| >= this
SHOULDER_MARGIN = 0.05  # m, in-plane distance of the wrist centre from the waist axis
ELBOW_MARGIN = 0.99  # |cos| of the elbow triangle's shoulder angle (arccos argument) <= this

CROSS_TOL = 1e-10  # the two libraries must agree to this (absolute)
IK_TOL = 1e-9  # an rtb IK solution must reproduce the pose to this (absolute, per element)

# The parameter table of /work/shared/puma560-parameters.md, standard DH, SI units.
# Columns: d, a, alpha, mass, COG r (x, y, z) in DH link frame i, Ixx, Iyy, Izz about the COG.
PARAMETER_FILE = "/work/shared/puma560-parameters.md"
DH_TABLE = np.array(
    [
        # d        a       alpha       m      rx       ry       rz      Ixx      Iyy      Izz
        [0.67183, 0.0, np.pi / 2, 0.0, 0.0, 0.0, 0.0, 0.0, 0.35, 0.0],
        [0.0, 0.4318, 0.0, 17.4, -0.3638, 0.006, 0.2275, 0.13, 0.524, 0.539],
        [0.15005, 0.0203, -np.pi / 2, 4.8, -0.0203, -0.0141, 0.070, 0.066, 0.086, 0.0125],
        [0.4318, 0.0, np.pi / 2, 0.82, 0.0, 0.019, 0.0, 1.8e-3, 1.3e-3, 1.8e-3],
        [0.0, 0.0, -np.pi / 2, 0.34, 0.0, 0.0, 0.0, 0.3e-3, 0.4e-3, 0.3e-3],
        [0.0, 0.0, 0.0, 0.09, 0.0, 0.0, 0.032, 0.15e-3, 0.15e-3, 0.04e-3],
    ]
)
QLIM_DEG = np.array([[-160, -45, -225, -110, -100, -266], [160, 225, 45, 170, 100, 266]], float)
JM = np.array([200e-6, 200e-6, 200e-6, 33e-6, 33e-6, 33e-6])
GEAR = np.array([-62.6111, 107.815, -53.7063, 76.0364, 71.923, 76.686])
GRAVITY = np.array([0.0, 0.0, -9.81])

# Sanity figures printed in the parameter file, with the number of decimals printed there.
SANITY_FK = {
    "qz": (np.zeros(6), np.array([0.4521, -0.1500, 1.1036])),
    "qr": (np.deg2rad([0.0, 90.0, -90.0, 0.0, 0.0, 0.0]), np.array([0.0203, -0.1500, 1.5354])),
}
# One unit of the last printed digit: y = -d3 = -0.15005 exactly, printed as -0.1500.
SANITY_FK_TOL = 1e-4
SANITY_Q_GRAVITY = np.array([0.1, 0.7, -2.0, 0.3, 0.4, 0.5])
SANITY_GRAVITY = np.array([0.0, 36.333, 8.514, -0.00313, 0.0210, 0.0])
SANITY_GRAVITY_TOL = np.array([0.5e-3, 0.5e-3, 0.5e-3, 0.5e-5, 0.5e-4, 0.5e-3])


class ReferenceMismatchError(RuntimeError):
    """The reference libraries disagree with each other or with the parameter file."""


def check(name: str, a: np.ndarray, b: np.ndarray, tol: float, record: dict[str, float]) -> None:
    """Assert ``|a - b| <= tol`` elementwise, record the maximum discrepancy under ``name``."""
    err = float(np.max(np.abs(np.asarray(a) - np.asarray(b))))
    record[name] = err
    print(f"  {name:<52s} max |diff| = {err:.3g}")
    if not err <= tol:
        raise ReferenceMismatchError(f"{name}: max |diff| {err:.3g} > {tol:.3g}")


def wrap(angle: np.ndarray) -> np.ndarray:
    """Wrap angles to (-pi, pi]."""
    return np.pi - np.mod(np.pi - angle, 2 * np.pi)


def link_constant(j: int) -> pin.SE3:
    """Constant part Tz(d) Tx(a) Rx(alpha) of DH link ``j`` (0-based) as a Pinocchio SE3."""
    d, a, alpha = DH_TABLE[j, :3]
    c, s = np.cos(alpha), np.sin(alpha)
    rot = np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])
    return pin.SE3(rot, np.array([a, 0.0, d]))


def build_pinocchio() -> pin.Model:
    """Build the arm joint by joint from ``DH_TABLE``: six revolute-Z joints with armature."""
    model = pin.Model()
    model.name = "puma560"
    parent = 0
    for j in range(6):
        placement = pin.SE3.Identity() if j == 0 else link_constant(j - 1)
        parent = model.addJoint(parent, pin.JointModelRZ(), placement, f"joint{j + 1}")
        mass, cog, i_cog = DH_TABLE[j, 3], DH_TABLE[j, 4:7], np.diag(DH_TABLE[j, 7:10])
        # The inertia is given in DH link frame j; the joint frame is that frame before link j's
        # constant part, so move it into the joint frame through link_constant(j).
        inertia_link = pin.Inertia(mass, cog, i_cog)
        model.appendBodyToJoint(parent, link_constant(j).act(inertia_link), pin.SE3.Identity())
    model.lowerPositionLimit = np.deg2rad(QLIM_DEG[0])
    model.upperPositionLimit = np.deg2rad(QLIM_DEG[1])
    model.armature = JM * GEAR**2
    model.gravity = pin.Motion(GRAVITY, np.zeros(3))
    return model


class PinArm:
    """The Pinocchio model with its workspace; methods are the quantities of one state."""

    def __init__(self) -> None:
        self.model = build_pinocchio()
        self.data = self.model.createData()

    def flange(self, q: np.ndarray) -> np.ndarray:
        """Flange pose (4, 4): the last joint frame composed with link 6's constant part."""
        pin.forwardKinematics(self.model, self.data, q)
        return (self.data.oMi[6] * link_constant(5)).homogeneous

    def jacobian(self, q: np.ndarray) -> np.ndarray:
        """Geometric Jacobian (6, 6) at the flange origin (= joint 6's), base-frame axes."""
        pin.computeJointJacobians(self.model, self.data, q)
        return pin.getJointJacobian(self.model, self.data, 6, pin.LOCAL_WORLD_ALIGNED)

    def inertia(self, q: np.ndarray) -> np.ndarray:
        """Joint-space inertia matrix, armature included; crba fills the upper triangle."""
        m = pin.crba(self.model, self.data, q)
        return np.triu(m) + np.triu(m, 1).T

    def gravity(self, q: np.ndarray) -> np.ndarray:
        """Gravity torque G(q)."""
        return pin.computeGeneralizedGravity(self.model, self.data, q).copy()

    def coriolis_torque(self, q: np.ndarray, qd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """C(q, qd) qd two ways: nonLinearEffects - G, and computeCoriolisMatrix @ qd."""
        nle = pin.nonLinearEffects(self.model, self.data, q, qd) - self.gravity(q)
        return nle, pin.computeCoriolisMatrix(self.model, self.data, q, qd) @ qd

    def rnea(self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> np.ndarray:
        """Inverse dynamics M qdd + C qd + G (armature included, no friction)."""
        return pin.rnea(self.model, self.data, q, qd, qdd).copy()


def wrist_geometry(robot: rtb.DHRobot, q: np.ndarray) -> tuple[float, float, float, float]:
    """In-plane wrist-centre coordinates (h, z) relative to the shoulder, elbow (h, z) likewise.

    The plane is the arm's plane: h along the x axis of link frame 1 (horizontal, at angle q1),
    z vertical, both measured from the shoulder (0, 0, d1). The wrist centre is the flange
    origin (d6 = a6 = 0); the elbow is the origin of DH frame 2.
    """
    u = np.array([np.cos(q[0]), np.sin(q[0]), 0.0])
    shoulder = np.array([0.0, 0.0, DH_TABLE[0, 0]])
    wrist = robot.fkine(q).t - shoulder
    elbow = robot.A([0, 1], q).t - shoulder
    return float(wrist @ u), float(wrist[2]), float(elbow @ u), float(elbow[2])


def far_from_singularities(robot: rtb.DHRobot, q: np.ndarray) -> bool:
    """True if ``q`` keeps the margins from the wrist, shoulder and elbow singularities."""
    a2, a3, d4 = DH_TABLE[1, 1], DH_TABLE[2, 1], DH_TABLE[3, 0]
    h, z, _, _ = wrist_geometry(robot, q)
    reach = np.hypot(h, z)
    cos_shoulder = (a2**2 - d4**2 - a3**2 + reach**2) / (2.0 * a2 * reach)
    return bool(
        abs(np.sin(q[4])) >= WRIST_MARGIN
        and abs(h) >= SHOULDER_MARGIN
        and abs(cos_shoulder) <= ELBOW_MARGIN
    )


def config_of(robot: rtb.DHRobot, q: np.ndarray) -> str:
    """The configuration letters of ``q`` from its geometry, independently of ``ikine_a``.

    r/l: the wrist centre is in front of (h > 0) or behind the shoulder in the arm's plane.
    u/d: the elbow is above or below the shoulder-wrist line.
    n/f: rtb's wrist convention: not flipped is q5 < 0 (ZYZ Euler angle theta >= 0, negated
    because alpha4 > 0), flipped is q5 > 0.
    """
    h, z, he, ze = wrist_geometry(robot, q)
    arm = "r" if h > 0 else "l"
    elbow = "u" if np.sign(h) * (h * ze - z * he) > 0 else "d"
    wrist = "f" if q[4] > 0 else "n"
    return arm + elbow + wrist


def draw_states(robot: rtb.DHRobot, rng: np.random.Generator) -> tuple[np.ndarray, ...]:
    """Draw ``N_STATES`` (q, qd, qdd); q uniform in the limits, rejected near singularities."""
    lo, hi = np.deg2rad(QLIM_DEG)
    accepted: list[np.ndarray] = []
    rejected = 0
    while len(accepted) < N_STATES:
        q = rng.uniform(lo, hi)
        if far_from_singularities(robot, q):
            accepted.append(q)
        else:
            rejected += 1
    qd = rng.uniform(-QD_MAX, QD_MAX, (N_STATES, 6))
    qdd = rng.uniform(-QDD_MAX, QDD_MAX, (N_STATES, 6))
    return np.array(accepted), qd, qdd, rejected


def rtb_ikine(robot: rtb.DHRobot, T: np.ndarray, k: int, ik_log: list[str]) -> np.ndarray:
    """All eight ``ikine_a`` solutions (8, 6) of pose ``T``, wrapped; NaN rows where rtb failed
    or returned a solution that misses the pose or has another configuration than asked."""
    sols = np.full((len(CONFIGS), 6), np.nan)
    for c, config in enumerate(CONFIGS):
        sol = robot.ikine_a(T, config)
        if not sol.success:
            ik_log.append(f"state {k} {config}: rtb failed ({sol.reason})")
            continue
        q = wrap(np.asarray(sol.q, float))
        miss = float(np.max(np.abs(robot.fkine(q).A - T)))
        if miss > IK_TOL:
            ik_log.append(f"state {k} {config}: fkine(solution) misses the pose by {miss:.3g}")
            continue
        if config_of(robot, q) != config:
            ik_log.append(f"state {k} {config}: solution is {config_of(robot, q)}")
            continue
        sols[c] = q
    return sols


def check_ikine_set(q: np.ndarray, sols: np.ndarray, k: int) -> None:
    """The drawn q must be one of the solutions (mod 2 pi), and the solutions distinct."""
    def dist(a: np.ndarray, b: np.ndarray) -> float:
        return float(np.max(np.abs(wrap(a - b))))

    if not any(dist(q, s) < 1e-9 for s in sols if np.all(np.isfinite(s))):
        raise ReferenceMismatchError(f"state {k}: the drawn q is none of rtb's IK solutions")
    for i in range(len(sols)):
        for j in range(i):
            if dist(sols[i], sols[j]) < 1e-6:
                raise ReferenceMismatchError(f"state {k}: IK {CONFIGS[i]} == {CONFIGS[j]}")


def check_sanity_figures(robot: rtb.DHRobot, arm: PinArm, record: dict[str, float]) -> None:
    """The parameter file's FK and gravity figures, from both libraries."""
    print("sanity figures of the parameter file")
    for name, (q, xyz) in SANITY_FK.items():
        check(f"rtb fkine({name}) position", robot.fkine(q).t, xyz, SANITY_FK_TOL, record)
        check(f"pin flange({name}) position", arm.flange(q)[:3, 3], xyz, SANITY_FK_TOL, record)
    q = SANITY_Q_GRAVITY
    for name, g in (("rtb gravload", robot.gravload(q)), ("pin gravity", arm.gravity(q))):
        err = np.abs(g - SANITY_GRAVITY)
        record[f"{name}(q_sanity) / printed precision"] = float(np.max(err / SANITY_GRAVITY_TOL))
        print(f"  {name}(q_sanity) = {np.array2string(g, precision=5)}")
        if np.any(err > SANITY_GRAVITY_TOL):
            raise ReferenceMismatchError(f"{name} at the sanity state: {g} != {SANITY_GRAVITY}")


def check_rtb_dynamics_terms(robot: rtb.DHRobot, q: np.ndarray, qd: np.ndarray,
                             qdd: np.ndarray, record: dict[str, float]) -> None:
    """Establish what rtb's inertia and rne include: armature yes, friction in rne only."""
    print("what rtb's dynamics include")
    no_armature = robot.copy()
    for link in no_armature.links:
        link.Jm = 0.0
    armature = np.array([[np.diag(robot.inertia(qk) - no_armature.inertia(qk))] for qk in q])
    check("rtb inertia - inertia(Jm=0) == diag(Jm G^2)", armature[:, 0], JM * GEAR**2,
          CROSS_TOL, record)
    no_friction = robot.nofriction(coulomb=True, viscous=True)
    diff = [robot.rne(*s) - no_friction.rne(*s) for s in zip(q, qd, qdd, strict=True)]
    check("rtb rne - rne(no friction) == -friction(qd)", np.array(diff),
          -np.array([robot.friction(v) for v in qd]), CROSS_TOL, record)


def make() -> tuple[dict[str, np.ndarray], dict[str, object]]:
    """Compute and cross-check all reference arrays; return them with their provenance."""
    robot = rtb.models.DH.Puma560()
    record: dict[str, float] = {}
    dh_rtb = np.array([[lk.d, lk.a, lk.alpha, lk.m, *lk.r, *np.diag(lk.I)] for lk in robot.links])
    check("rtb Puma560 link parameters vs the table", dh_rtb, DH_TABLE, 1e-12, record)
    arm = PinArm()
    check_sanity_figures(robot, arm, record)

    rng = np.random.default_rng(SEED)
    q, qd, qdd, rejected = draw_states(robot, rng)
    check_rtb_dynamics_terms(robot, q, qd, qdd, record)

    ik_log: list[str] = []
    fkine = np.array([robot.fkine(qk).A for qk in q])
    jacob0 = np.array([robot.jacob0(qk) for qk in q])
    ikine = np.array([rtb_ikine(robot, T, k, ik_log) for k, T in enumerate(fkine)])
    for k in range(N_STATES):
        check_ikine_set(q[k], ikine[k], k)

    M = np.array([arm.inertia(qk) for qk in q])
    G = np.array([arm.gravity(qk) for qk in q])
    cqd_pair = [arm.coriolis_torque(qk, vk) for qk, vk in zip(q, qd, strict=True)]
    Cqd = np.array([nle for nle, _ in cqd_pair])
    rnea = np.array([arm.rnea(*s) for s in zip(q, qd, qdd, strict=True)])
    friction = np.array([robot.friction(v) for v in qd])

    print("cross-checks rtb vs Pinocchio (64 states)")
    states = list(zip(q, qd, qdd, strict=True))
    no_friction = robot.nofriction(coulomb=True, viscous=True)
    check("pin flange vs rtb fkine", np.array([arm.flange(qk) for qk in q]), fkine,
          CROSS_TOL, record)
    check("pin joint-6 jacobian vs rtb jacob0", np.array([arm.jacobian(qk) for qk in q]),
          jacob0, CROSS_TOL, record)
    check("pin crba vs rtb inertia", M, np.array([robot.inertia(qk) for qk in q]),
          CROSS_TOL, record)
    check("pin gravity vs rtb gravload", G, np.array([robot.gravload(qk) for qk in q]),
          CROSS_TOL, record)
    check("pin nle - G vs computeCoriolisMatrix @ qd", Cqd,
          np.array([c for _, c in cqd_pair]), CROSS_TOL, record)
    check("pin nle - G vs rtb coriolis @ qd", Cqd,
          np.array([robot.coriolis(qk, vk) @ vk for qk, vk, _ in states]), CROSS_TOL, record)
    check("pin rnea vs M qdd + Cqd + G", rnea,
          np.einsum("nij,nj->ni", M, qdd) + Cqd + G, CROSS_TOL, record)
    check("pin rnea vs rtb rne (friction removed)", rnea,
          np.array([no_friction.rne(*s) for s in states]), CROSS_TOL, record)

    arrays = {
        "q": q, "qd": qd, "qdd": qdd, "fkine": fkine, "jacob0": jacob0, "ikine": ikine,
        "M": M, "G": G, "Cqd": Cqd, "rnea": rnea, "friction": friction,
        "configs": np.array(CONFIGS),
    }
    provenance = provenance_of(rejected, ik_log, record)
    return arrays, provenance


def provenance_of(rejected: int, ik_log: list[str], record: dict[str, float]) -> dict[str, object]:
    """The JSON provenance record of the fixture."""
    versions = {
        name: metadata.version(name)
        for name in ("roboticstoolbox-python", "spatialmath-python", "pin", "numpy")
    }
    versions["python"] = platform.python_version()
    return {
        "script": "tools/make_reference.py",
        "command": "python tools/make_reference.py",
        "parameter_source": PARAMETER_FILE,
        "date_utc": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        "seed": SEED,
        "rng": "numpy.random.default_rng(seed): q (rejection sampled), then qd, then qdd",
        "versions": versions,
        "sampling": {
            "n_states": N_STATES,
            "q": "uniform within the joint limits of the parameter file (QLIM_DEG)",
            "qd": f"uniform in +-{QD_MAX} rad/s",
            "qdd": f"uniform in +-{QDD_MAX} rad/s^2",
            "singularity_margins": {
                "wrist |sin q5| >=": WRIST_MARGIN,
                "shoulder: in-plane wrist-centre distance from the waist axis (m) >=":
                    SHOULDER_MARGIN,
                "elbow: |cos of the shoulder angle of the elbow triangle| <=": ELBOW_MARGIN,
            },
            "margin_reason": "near a singularity two IK solutions merge and q4/q6 become "
            "arbitrary, so an angle-by-angle comparison would be ill-posed; with these "
            "margins rtb's ikine_a reproduced every pose (see ikine_rejections)",
            "draws_rejected_by_margins": rejected,
        },
        "arrays": {
            "q": "(N, 6) rad, joint angles as drawn (not wrapped)",
            "qd": "(N, 6) rad/s",
            "qdd": "(N, 6) rad/s^2",
            "fkine": "(N, 4, 4) flange pose in base frame; rtb Puma560().fkine(q).A",
            "jacob0": "(N, 6, 6) geometric Jacobian, rows vx vy vz wx wy wz; rtb jacob0(q)",
            "ikine": "(N, 8, 6) rad, rtb ikine_a(fkine[k], configs[c]).q wrapped to (-pi, pi]; "
            "NaN row where rtb failed, missed the pose by > 1e-9, or the solution's geometry "
            "is not the configuration asked for",
            "M": "(N, 6, 6) joint-space inertia incl. armature Jm G^2; Pinocchio crba, "
            "symmetrised",
            "G": "(N, 6) N m gravity torque; Pinocchio computeGeneralizedGravity",
            "Cqd": "(N, 6) N m Coriolis/centripetal torque C(q, qd) qd; Pinocchio "
            "nonLinearEffects - computeGeneralizedGravity",
            "rnea": "(N, 6) N m, M qdd + C qd + G (armature, no friction); Pinocchio rnea",
            "friction": "(N, 6) N m joint friction torque at qd (negative for positive qd): "
            "-(B G^2 qd + Tc |G|), Tc by the sign of qd; rtb Puma560().friction(qd)",
            "configs": "(8,) the IK configuration order of axis 1 of ikine",
        },
        "pinocchio_model": "built joint by joint from the literal table in the script "
        "(copied from the parameter file): six JointModelRZ, placement of joint i = "
        "Tz(d)Tx(a)Rx(alpha) of link i-1 (identity for joint 1), body inertia (mass, COG, "
        "diagonal inertia about the COG in DH link frame i) moved into joint frame i through "
        "link i's constant part, armature = Jm G^2, gravity (0, 0, -9.81)",
        "verified": [
            "rtb's Puma560 link parameters equal the script's table (to 1e-12)",
            "the parameter file's FK (qz, qr) and gravity sanity figures, from rtb and "
            "Pinocchio (FK to 1e-4: its y = -0.1500 is d3 = -0.15005 rounded at the half; "
            "gravity to half a unit of each printed digit)",
            "rtb inertia includes armature: inertia - inertia(Jm = 0) = diag(Jm G^2)",
            "rtb rne includes armature and friction: rne - nofriction(coulomb, viscous).rne = "
            "-friction(qd); the rnea comparison is against the friction-free copy",
            "Pinocchio rnea includes armature: rnea = M qdd + Cqd + G with M from crba",
            "the drawn q is one of rtb's eight IK solutions and the eight are distinct",
        ],
        "rtb_ikine_note": "roboticstoolbox-python's analytic IK once returned the wrong elbow; "
        "every solution is therefore checked by fkine and by an independent geometric "
        "classification of its configuration, and NaN-ed if wrong",
        "ikine_rejections": ik_log,
        "cross_check_tolerance": CROSS_TOL,
        "cross_check_max_abs_diff": record,
    }


def main() -> None:
    """Make, check and write the fixtures."""
    arrays, provenance = make()
    FIXTURES.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(NPZ_PATH, **arrays)
    JSON_PATH.write_text(json.dumps(provenance, indent=2) + "\n")
    print(f"wrote {NPZ_PATH.relative_to(ROOT)} and {JSON_PATH.relative_to(ROOT)}")
    if provenance["ikine_rejections"]:
        print(f"{len(provenance['ikine_rejections'])} IK solutions NaN-ed, see the JSON")


if __name__ == "__main__":
    main()
