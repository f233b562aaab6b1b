"""An in-process closed loop for tests: the real SimArm, Estimator and Safety with one controller.

The loop's cycle (read -> estimate -> controller -> safety -> write) stepped as fast as Python
runs, with no daemon, no pacing and no real-time waiting: control time advances by exactly one
period per cycle, as in the real loop, so the physics is the same.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from srtk_cli.backends.sim import SimArm
from srtk_cli.calibration import ArmConstants, load_constants, q_to_ev
from srtk_cli.controllers.base import Controller
from srtk_cli.estimator import Estimator
from srtk_cli.safety import HOLD_FLAGS, POWER_OFF_FLAGS, Safety

DT = 0.001


@dataclass
class Arm:
    """A powered simulated arm with the loop's estimator and safety."""

    sim: SimArm
    estimator: Estimator
    safety: Safety

    @classmethod
    def make(
        cls,
        constants: ArmConstants | None = None,
        *,
        seed: int | None = None,
        q0: np.ndarray | None = None,
        counter_start: np.ndarray | None = None,
        calibrated: bool = True,
        loop_constants: ArmConstants | None = None,
    ) -> Arm:
        """Power up a SimArm built from `constants`; the estimator and safety use
        `loop_constants` (default: the same), and with `calibrated` the estimator is given
        the true offset (`true_offset`)."""
        c = load_constants() if constants is None else constants
        lc = c if loop_constants is None else loop_constants
        sim = SimArm(c, seed=seed, q0=q0, counter_start=counter_start, dt=DT)
        arm = cls(sim, Estimator(lc, dt=DT), Safety(lc))
        if calibrated:
            arm.estimator.set_calibration(arm.true_offset())
        sim.set_power(True)
        return arm

    def true_offset(self) -> np.ndarray:
        """The hidden offset (counts) with EV = counter + offset, from the sim's truth:
        the sim's counter reads floor(EV_true) plus a constant set at power-on."""
        q_true, _ = self.sim.truth()
        ev_int = np.floor(q_to_ev(q_true, self.sim.c))
        return ev_int - self.sim.read().encoder

    def q_true(self) -> np.ndarray:
        """The true joint angles, rad."""
        return self.sim.truth()[0]


@dataclass
class Run:
    """What one closed-loop run did, cycle by cycle (arrays with a leading cycle axis)."""

    t: np.ndarray
    q: np.ndarray  # the estimator's q
    qd: np.ndarray  # the estimator's qd
    q_true: np.ndarray
    q_des: np.ndarray
    qd_des: np.ndarray
    qdd_des: np.ndarray
    tau_cmd: np.ndarray  # the controller's command
    tau: np.ndarray  # applied (after safety)
    faults: int  # OR of every cycle's fault bitmask
    done: bool  # the controller returned done
    events: list[dict] = field(default_factory=list)

    @property
    def cycles(self) -> int:
        """Number of cycles run."""
        return len(self.t)


def run(arm: Arm, controller: Controller, max_time: float) -> Run:
    """Step `controller` on `arm` until it is done, safety ends the run, or `max_time` s."""
    keys = ("t", "q", "qd", "q_true", "q_des", "qd_des", "qdd_des", "tau_cmd", "tau")
    rows: dict[str, list] = {k: [] for k in keys}
    faults_all = 0
    done = False
    arm.safety.begin_run()
    for k in range(round(max_time / DT) + 1):
        t = k * DT
        state = arm.estimator.update(arm.sim.read())
        out = controller.update(state, t)
        tau, volts, faults = arm.safety.apply(state, out)
        faults_all |= faults
        for key, value in (
            ("t", t),
            ("q", state.q),
            ("qd", state.qd),
            ("q_true", arm.q_true()),
            ("q_des", out.q_des),
            ("qd_des", out.qd_des),
            ("qdd_des", out.qdd_des),
            ("tau_cmd", out.tau),
            ("tau", tau),
        ):
            rows[key].append(np.array(value))
        if faults & POWER_OFF_FLAGS:
            arm.sim.set_power(False)
            break
        if faults & HOLD_FLAGS:
            break
        arm.sim.write(volts)
        if out.done:
            done = True
            break
    events = list(arm.safety.events)
    arm.safety.events.clear()
    return Run(
        **{k: np.array(v) for k, v in rows.items()}, faults=faults_all, done=done, events=events
    )
