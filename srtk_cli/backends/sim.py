"""The simulated PUMA 560 at the level of its signals (the embedded default backend).

What the loop sees is what a real arm's interface gives: incremental encoder counters that
start at an unknown value, index pulses once per motor revolution, noisy potentiometers,
DAC-driven current amplifiers, arm power and brakes. Underneath, `srtk_cli.puma560` supplies
the rigid-body dynamics with armature inertia and joint friction (paper eq. 32 plus friction).

Integration: each `write()` advances the world by exactly `dt` (one loop period) in
`substeps` steps of semi-implicit (symplectic) Euler with the joint torque held constant
(zero-order hold, as the amplifiers do). Semi-implicit Euler rather than RK4 because Coulomb
friction is discontinuous at zero velocity: a higher-order method gains nothing across the
switch, while a first-order step lets each substep decide cleanly whether a joint sticks. The
arm's own dynamics are slow against 1 ms (the fastest mode, the controller's, is ~30 rad/s),
so the step is well inside the method's stability bound.

Static friction: a joint whose velocity reaches or crosses zero is stopped at zero. A joint at
rest stays at rest while the torque needed to hold it (found with the other joints free, so
the coupling through M(q) is included) is within its Coulomb level in that direction; when it
exceeds it, the joint breaks free with Coulomb friction opposing the motion. Joints therefore
never chatter across zero.
"""

from __future__ import annotations

import numpy as np
from scipy.linalg.lapack import dposv

from srtk_cli.backends.base import Backend
from srtk_cli.calibration import ArmConstants, amplifier_torque, q_to_ev
from srtk_cli.puma560 import QLIM, QR, accel, fkine, friction, gravity, inertia, jacobian
from srtk_cli.types import NAN3, Signals


def _vector(value: object, n: int, name: str) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.shape != (n,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"sim: {name} must be {n} finite numbers, got {value!r}")
    return arr.copy()


class SimArm(Backend):
    """A simulated PUMA 560: dynamics, encoders, index pulses, potentiometers, amplifiers."""

    name = "sim"

    def __init__(
        self,
        constants: ArmConstants,
        seed: int | None = None,
        q0: np.ndarray | None = None,
        counter_start: np.ndarray | None = None,
        dt: float = 0.001,
        force_sensor: bool = False,
    ) -> None:
        c = constants
        if not dt > 0:
            raise ValueError(f"sim: dt must be positive, got {dt!r}")
        self.c = c
        self.dt = float(dt)
        self._h = self.dt / c.sim_substeps
        self._rng = np.random.default_rng(seed)
        rng = self._rng
        if q0 is None:
            q0 = QR + rng.uniform(-c.sim_pose_spread, c.sim_pose_spread, 6)
        q0 = _vector(q0, 6, "q0")
        if np.any(q0 < QLIM[0]) or np.any(q0 > QLIM[1]):
            raise ValueError(f"sim: q0 {np.degrees(q0).round(2)} deg is outside the joint limits")
        if counter_start is None:
            low, high = c.sim_counter_start_range
            counter_start = rng.integers(low, high, 6, endpoint=True)
        start = np.asarray(counter_start)
        if start.shape != (6,) or not np.issubdtype(start.dtype, np.integer):
            raise ValueError(f"sim: counter_start must be 6 integers, got {counter_start!r}")
        pot_bias = rng.uniform(-c.sim_pot_bias_volts, c.sim_pot_bias_volts, 6)
        self._inv_ps = 1.0 / c.ps
        self._pot_zero = pot_bias - c.pi / c.ps
        self.q = q0
        self.qd = np.zeros(6)
        ev = q_to_ev(q0, c)
        # counter = floor(true EV) + offset, so the counter reads counter_start at power-on
        self._counter_offset = start.astype(np.int64) - np.floor(ev).astype(np.int64)
        self._inv_e_delta = 1.0 / c.e_delta
        self._pulse = self._pulse_interval(ev)
        self._index_count = np.zeros(6, np.int64)
        self._index_seq = np.zeros(6, np.int64)
        self.power = False
        self.brakes = True
        self.force_sensor = force_sensor
        self._lsb = 2.0 * c.dac_volts_max / 2**c.dac_bits
        # Coulomb levels at the joint (N m, positive) for motion in +q and in -q
        self._c_pos = -friction(np.full(6, 1e-300))
        self._c_neg = friction(np.full(6, -1e-300))
        self._c_mid = (self._c_pos - self._c_neg) / 2  # held while |b - mid| <= half
        self._c_half = (self._c_pos + self._c_neg) / 2
        self._all = np.ones(6, bool)
        self._ext_force = np.zeros(3)
        self._ext_tau = np.zeros(6)
        self._ext_steps = 0
        self._m: np.ndarray | None = None

    # -- the signals --------------------------------------------------------------------

    def _pulse_interval(self, ev: np.ndarray) -> np.ndarray:
        """k such that the true EV lies between index pulses k and k + 1 (float integers)."""
        return np.floor((ev - self.c.e_first) * self._inv_e_delta)

    def read(self) -> Signals:
        """Encoders, latched index pulses, potentiometers, force sensor, power and brakes."""
        c = self.c
        ev = q_to_ev(self.q, c)
        counts = np.floor(ev).astype(np.int64) + self._counter_offset
        # PV = (EV - PI) / PS + bias + noise: eq. (1) inverted, plus the pot's errors
        pot = ev * self._inv_ps + self._pot_zero + c.pot_noise_volts * self._rng.standard_normal(6)
        np.minimum(np.maximum(pot, c.pot_volts_range[0], out=pot), c.pot_volts_range[1], out=pot)
        if self.force_sensor:
            force = fkine(self.q)[:3, :3].T @ (self._ext_force if self._ext_steps else np.zeros(3))
        else:
            force = NAN3.copy()
        return Signals(
            counts,
            self._index_count.copy(),
            self._index_seq.copy(),
            pot,
            force,
            self.power,
            self.brakes,
        )

    def truth(self) -> tuple[np.ndarray, np.ndarray]:
        """The true joint state (q rad, qd rad/s)."""
        return self.q.copy(), self.qd.copy()

    # -- the actuators ------------------------------------------------------------------

    def set_power(self, on: bool) -> None:
        """Power on releases the brakes; power off disables the amplifiers and brakes."""
        self.power = bool(on)
        self.brakes = not self.power
        if self.brakes:
            self.qd[:] = 0.0

    def apply_external(
        self,
        force: np.ndarray | None = None,
        joint_torque: np.ndarray | None = None,
        duration: float = 0.0,
    ) -> None:
        """Push the arm: a force (3,) N at the wrist centre in the base frame, or a joint
        torque (6,) N m, for `duration` seconds of simulated time."""
        if (force is None) == (joint_torque is None):
            raise ValueError("sim: push needs exactly one of force (3,) or joint_torque (6,)")
        if not (isinstance(duration, int | float) and np.isfinite(duration) and duration >= 0):
            raise ValueError(f"sim: push duration must be non-negative seconds, got {duration!r}")
        self._ext_force = np.zeros(3) if force is None else _vector(force, 3, "force")
        self._ext_tau = np.zeros(6) if joint_torque is None else _vector(joint_torque, 6, "torque")
        self._ext_steps = round(duration / self.dt)

    def write(self, dac_volts: np.ndarray) -> None:
        """Apply the DAC command for one period and advance the world by `dt`."""
        c = self.c
        if self._ext_steps:
            self._ext_steps -= 1
        if not self.power:
            return  # brakes on: nothing moves
        volts = np.round(dac_volts / self._lsb) * self._lsb  # DAC quantisation
        np.clip(volts, -c.dac_volts_max, c.dac_volts_max, out=volts)
        tau = amplifier_torque(volts, c)
        if self._ext_steps:
            tau = tau + self._ext_tau
            if self._ext_force.any():
                tau += jacobian(self.q)[:3].T @ self._ext_force
        self._m = None
        for _ in range(c.sim_substeps):
            if not self._substep(tau):
                return  # held at rest by static friction: the later substeps are the same
        pulse = self._pulse_interval(q_to_ev(self.q, c))
        crossed = pulse != self._pulse
        if crossed.any():
            edge_ev = c.e_first + np.maximum(pulse, self._pulse) * c.e_delta
            latched = np.floor(edge_ev).astype(np.int64) + self._counter_offset
            self._index_count[crossed] = latched[crossed]
            self._index_seq[crossed] += 1
            self._pulse = pulse

    # -- the physics --------------------------------------------------------------------

    def _substep(self, tau: np.ndarray) -> bool:
        """One semi-implicit Euler step; False if the whole arm stayed at rest."""
        qd = self.qd
        if not qd.any():
            # All at rest: the generalised force is tau - G(q) (no velocity, no Coulomb yet).
            b = tau - gravity(self.q)
            if (np.abs(b - self._c_mid) <= self._c_half).all():
                return False
            qdd = self._stiction(self._all, b)
        else:
            qdd = accel(self.q, qd, tau)
            rest = qd == 0.0
            if rest.any():
                qdd = self._stiction(rest, self._inertia() @ qdd)
        qd_new = qd + self._h * qdd
        qd_new *= qd * qd_new >= 0.0  # a joint whose velocity crossed zero stops there
        self.qd = qd_new
        self.q = self.q + self._h * qd_new
        return True

    def _inertia(self) -> np.ndarray:
        if self._m is None:
            self._m = inertia(self.q)  # M changes negligibly within one period
        return self._m

    def _stiction(self, rest: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Accelerations with the joints at rest held by static friction where it suffices.

        b is the generalised force M qdd_free (torque less gravity, Coriolis and the friction
        of the moving joints). The stuck set S has qdd_S = 0, the free set F solves
        M_FF qdd_F = b_F, and joint i in S moves under the drive b_i - M_iF qdd_F unless
        static friction holds it. A stuck joint whose drive exceeds its Coulomb level is
        released (largest excess first) with Coulomb friction opposing its motion.
        """
        m = self._inertia()
        b = b.copy()
        stuck = rest.copy()
        while True:
            free = ~stuck
            qdd = np.zeros(6)
            if free.any():
                qdd[free] = dposv(m[free][:, free], b[free])[1]
            idx = np.flatnonzero(stuck)
            if idx.size == 0:
                return qdd
            drive = b[idx] - m[idx] @ qdd
            excess = np.maximum(drive - self._c_pos[idx], -self._c_neg[idx] - drive)
            k = int(np.argmax(excess))
            if excess[k] <= 0.0:
                return qdd
            j = idx[k]
            stuck[j] = False
            b[j] += -self._c_pos[j] if drive[k] > 0 else self._c_neg[j]
