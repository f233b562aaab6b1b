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

_NOISE_ROWS = 256  # potentiometer noise drawn this many readings at a time
_count_nonzero = np.count_nonzero


def _vector(value: object, n: int, name: str) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.shape != (n,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"sim: {name} must be {n} finite numbers, got {value!r}")
    return arr.copy()


def _frozen(arr: np.ndarray) -> np.ndarray:
    arr.flags.writeable = False
    return arr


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
        # Replaced (never mutated) when a pulse is latched, so read() hands them out uncopied.
        self._index_count = _frozen(np.zeros(6, np.int64))
        self._index_seq = _frozen(np.zeros(6, np.int64))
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
        # Per-cycle constants and work buffers (the loop's critical path allocates little).
        self._v_low, self._v_high = np.full(6, -c.dac_volts_max), np.full(6, c.dac_volts_max)
        self._pot_low = np.full(6, c.pot_volts_range[0])
        self._pot_high = np.full(6, c.pot_volts_range[1])
        self._noise = np.empty((0, 6))  # rows of pot_zero + noise, drawn _NOISE_ROWS at a time
        self._noise_next = 0
        self._ev, self._ev_q = ev, q0  # EV of the q it was computed for (q is never mutated)
        self._g, self._g_q = None, None  # gravity(q) of the q it was computed for
        self._zero6 = np.zeros(6)
        self._buf = np.empty(6)
        self._flags = np.empty(6, bool)
        self._reduced_cache: dict[bytes, tuple] = {}  # _reduced's, for the present M
        # Per stuck set (key: the stuck mask's bytes): the M_FF index, I_FF, S as indices,
        # I_S (rows of I), and the Coulomb levels of S (+q, and -q negated).
        self._split = {}
        for bits in range(64):
            stuck = np.array([bits >> j & 1 for j in range(6)], bool)
            free, idx = np.flatnonzero(~stuck), np.flatnonzero(stuck)
            self._split[stuck.tobytes()] = (
                np.ix_(free, free),
                np.eye(free.size),
                idx,
                np.eye(6)[idx],
                self._c_pos[idx],
                -self._c_neg[idx],
            )

    # -- the signals --------------------------------------------------------------------

    def _pulse_interval(self, ev: np.ndarray) -> np.ndarray:
        """k such that the true EV lies between index pulses k and k + 1 (float integers)."""
        return np.floor((ev - self.c.e_first) * self._inv_e_delta)

    def read(self) -> Signals:
        """Encoders, latched index pulses, potentiometers, force sensor, power and brakes."""
        q = self.q
        ev = self._ev if self._ev_q is q else q_to_ev(q, self.c)
        counts = np.floor(ev).astype(np.int64)
        counts += self._counter_offset
        # PV = (EV - PI) / PS + bias + noise: eq. (1) inverted, plus the pot's errors
        k = self._noise_next
        if k == len(self._noise):
            c = self.c
            noise = self._rng.standard_normal((_NOISE_ROWS, 6))
            self._noise = self._pot_zero + c.pot_noise_volts * noise
            k = 0
        self._noise_next = k + 1
        pot = ev * self._inv_ps
        pot += self._noise[k]
        np.maximum(pot, self._pot_low, out=pot)
        np.minimum(pot, self._pot_high, out=pot)
        if self.force_sensor:
            force = fkine(q)[:3, :3].T @ (self._ext_force if self._ext_steps else np.zeros(3))
        else:
            force = NAN3.copy()
        return Signals(
            counts,
            self._index_count,
            self._index_seq,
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
        volts = np.divide(dac_volts, self._lsb)  # DAC quantisation
        np.rint(volts, volts)
        volts *= self._lsb
        np.maximum(volts, self._v_low, out=volts)
        np.minimum(volts, self._v_high, out=volts)
        tau = amplifier_torque(volts, c)
        if self._ext_steps:
            tau = tau + self._ext_tau
            if self._ext_force.any():
                tau += jacobian(self.q)[:3].T @ self._ext_force
        self._m = None
        self._reduced_cache.clear()
        for _ in range(c.sim_substeps):
            if not self._substep(tau):
                return  # held at rest by static friction: the later substeps are the same
        q = self.q
        ev = self._ev = q_to_ev(q, c)
        self._ev_q = q
        pulse = self._pulse_interval(ev)
        crossed = pulse != self._pulse
        if _count_nonzero(crossed):
            edge_ev = c.e_first + np.maximum(pulse, self._pulse) * c.e_delta
            latched = np.floor(edge_ev).astype(np.int64) + self._counter_offset
            index_count, index_seq = self._index_count.copy(), self._index_seq.copy()
            index_count[crossed] = latched[crossed]
            index_seq[crossed] += 1
            self._index_count, self._index_seq = _frozen(index_count), _frozen(index_seq)
            self._pulse = pulse

    # -- the physics --------------------------------------------------------------------

    def _substep(self, tau: np.ndarray) -> bool:
        """One semi-implicit Euler step; False if the whole arm stayed at rest."""
        qd, q = self.qd, self.q
        if not _count_nonzero(qd):
            # All at rest: the generalised force is tau - G(q) (no velocity, no Coulomb yet).
            if self._g_q is not q:
                self._g, self._g_q = gravity(q), q
            b = tau - self._g
            buf, flags = self._buf, self._flags
            np.subtract(b, self._c_mid, buf)
            np.abs(buf, buf)
            np.less_equal(buf, self._c_half, flags)
            if _count_nonzero(flags) == 6:
                return False
            qdd = self._stiction(self._all, b)
        else:
            qdd = accel(q, qd, tau)
            rest = np.equal(qd, 0.0, self._flags)
            if _count_nonzero(rest):
                qdd = self._stiction(rest, self._inertia() @ qdd)
        qd_new = qdd * self._h
        qd_new += qd
        buf = np.multiply(qd, qd_new, self._buf)
        qd_new *= np.greater_equal(buf, self._zero6, self._flags)  # a joint whose velocity
        self.qd = qd_new  # crossed zero stops there
        q_new = qd_new * self._h
        q_new += q
        self.q = q_new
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
        stuck = rest.copy()
        while True:
            q_map, d_map, idx, c_pos, c_neg = self._reduced(stuck)
            qdd = q_map @ b
            if idx.size == 0:
                return qdd
            drive = d_map @ b
            excess = np.maximum(drive - c_pos, c_neg - drive)
            k = int(excess.argmax())
            if excess[k] <= 0.0:
                return qdd
            j = idx[k]
            stuck[j] = False
            b = b.copy()
            b[j] += -self._c_pos[j] if drive[k] > 0 else self._c_neg[j]

    def _reduced(self, stuck: np.ndarray) -> tuple:
        """For a stuck set S (free set F) and the present M: the map Q of b to qdd (qdd_F =
        M_FF^-1 b_F, qdd_S = 0), the map D of b to the stuck joints' drive b_S - M_SF qdd_F,
        S as indices, and the Coulomb levels of S (+q, and -q negated). Cached per M."""
        key = stuck.tobytes()
        reduced = self._reduced_cache.get(key)
        if reduced is None:
            m = self._inertia()
            block, eye_f, idx, eye_s, c_pos, c_neg = self._split[key]
            q_map = np.zeros((6, 6))
            if eye_f.size:
                q_map[block] = dposv(m[block], eye_f)[1]
            d_map = eye_s - m[idx] @ q_map
            reduced = self._reduced_cache[key] = (q_map, d_map, idx, c_pos, c_neg)
        return reduced
