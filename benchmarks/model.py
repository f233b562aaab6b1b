"""Benchmark srtk's PUMA 560 model, side by side with roboticstoolbox-python and Pinocchio.

Run from the repository root::

    python benchmarks/model.py

Prints the median per-call time (microseconds) of srtk_cli.puma560's functions and, when the
optional ``reference`` extras are installed, of the corresponding rtb and Pinocchio calls, the
ratios ours/theirs against the targets, and the speed-up of the batch forms at N = 1000. The
Pinocchio model is the one ``tools/make_reference.py`` builds from the parameter table (that
script needs both extras). Each figure is the median of REPEAT timings, because this machine is
a noisy shared VM; the machine's description is printed first. OPENBLAS_CORETYPE is reported,
never set.
"""

from __future__ import annotations

import os
import platform
import statistics
import sys
import timeit
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from srtk_cli import puma560 as ours

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tools"))

try:
    import roboticstoolbox as rtb
except ImportError:
    rtb = None
try:
    import pinocchio as pin
    from make_reference import build_pinocchio
except ImportError:
    pin = None

REPEAT = 7
NUMBER = 1000  # calls per timing, fewer for slow calls (so one timing stays ~TIMING_BUDGET)
TIMING_BUDGET = 0.25  # s
N_BATCH = 1000
SEED = 1

Call = Callable[[], object]


def per_call_us(fn: Call, number: int = NUMBER) -> float:
    """Median over REPEAT timings of the per-call time of ``fn``, in microseconds."""
    timer = timeit.Timer(fn)
    one = min(timer.repeat(repeat=3, number=1))
    number = max(1, min(number, int(TIMING_BUDGET / max(one, 1e-9))))
    return statistics.median(timer.repeat(repeat=REPEAT, number=number)) / number * 1e6


@dataclass
class Row:
    """One function: our call, the references' calls, and the target to print beside them."""

    name: str
    ours: Call
    rtb: tuple[str, Call] | None
    pin: tuple[str, Call] | None
    target: str
    met: Callable[[float, float | None, float | None], bool | None]


def versus_rtb(t: float, t_rtb: float | None, _t_pin: float | None) -> bool | None:
    """Target: ours no slower than rtb."""
    return None if t_rtb is None else t <= t_rtb


def random_state(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A state with q uniform in the joint limits, qd in +-2 rad/s, qdd in +-5 rad/s^2."""
    return rng.uniform(*ours.QLIM), rng.uniform(-2, 2, 6), rng.uniform(-5, 5, 6)


def rows(q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> list[Row]:
    """The single-call comparisons, at one state."""
    T = ours.fkine(q)
    tau = ours.rne(q, qd, qdd) - ours.friction(qd)
    configs = ("lun", "luf", "ldn", "ldf", "run", "ruf", "rdn", "rdf")
    r = rtb.models.DH.Puma560() if rtb else None
    if pin:
        m = build_pinocchio()
        d = m.createData()

        def pin_fk() -> np.ndarray:
            pin.forwardKinematics(m, d, q)
            return d.oMi[6].homogeneous

        def pin_jac() -> np.ndarray:
            pin.computeJointJacobians(m, d, q)
            return pin.getJointJacobian(m, d, 6, pin.LOCAL_WORLD_ALIGNED)

    def ref(lib: object, label: str, fn: Callable[[], object]) -> tuple[str, Call] | None:
        return (label, fn) if lib else None

    return [
        Row("fkine", lambda: ours.fkine(q),
            ref(r, "fkine(q).A", lambda: r.fkine(q).A),
            ref(pin, "forwardKinematics+oMi", lambda: pin_fk()), "<= rtb", versus_rtb),
        Row("jacobian", lambda: ours.jacobian(q),
            ref(r, "jacob0", lambda: r.jacob0(q)),
            ref(pin, "computeJointJacobians+get", lambda: pin_jac()), "<= rtb", versus_rtb),
        Row("ikine (all 8)", lambda: ours.ikine(T),
            ref(r, "ikine_a x 8 configs", lambda: [r.ikine_a(T, c) for c in configs]),
            None, "< 50 us", lambda t, _r, _p: t < 50.0),
        Row("ikine (all 8) vs 1 config", lambda: ours.ikine(T),
            ref(r, "ikine_a('lun')", lambda: r.ikine_a(T, "lun")),
            None, "", lambda _t, _r, _p: None),
        Row("inertia", lambda: ours.inertia(q),
            ref(r, "inertia", lambda: r.inertia(q)),
            ref(pin, "crba", lambda: pin.crba(m, d, q)), "<= rtb", versus_rtb),
        Row("gravity", lambda: ours.gravity(q),
            ref(r, "gravload", lambda: r.gravload(q)),
            ref(pin, "computeGeneralizedGravity", lambda: pin.computeGeneralizedGravity(m, d, q)),
            "<= rtb", versus_rtb),
        Row("rne", lambda: ours.rne(q, qd, qdd),
            ref(r, "rne (incl. friction)", lambda: r.rne(q, qd, qdd)),
            ref(pin, "rnea", lambda: pin.rnea(m, d, q, qd, qdd)), "<= rtb", versus_rtb),
        Row("accel", lambda: ours.accel(q, qd, tau),
            ref(r, "accel", lambda: r.accel(q, qd, tau)),
            ref(pin, "aba (no friction)", lambda: pin.aba(m, d, q, qd, tau)),
            "<= 5x pin aba", lambda t, _r, t_pin: None if t_pin is None else t <= 5 * t_pin),
    ]


def fmt(x: float | None, spec: str = "9.2f") -> str:
    """Format a number, or a dash for a missing one."""
    return f"{'-':>{spec.split('.')[0]}}" if x is None else f"{x:{spec}}"


def verdict(ok: bool | None) -> str:
    """The target column's verdict."""
    return {True: "met", False: "MISSED", None: ""}[ok]


def print_machine() -> None:
    """CPU count, CPU model, Python, numpy and reference versions, OPENBLAS_CORETYPE."""
    model = "unknown"
    if Path("/proc/cpuinfo").exists():
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    affinity = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else "?"
    print(f"machine: {platform.machine()} {model}; CPUs {os.cpu_count()} (usable {affinity})")
    print(f"python {platform.python_version()}, numpy {np.__version__}, "
          f"rtb {rtb.__version__ if rtb else 'not installed'}, "
          f"pinocchio {pin.__version__ if pin else 'not installed'}")
    print(f"OPENBLAS_CORETYPE={os.environ.get('OPENBLAS_CORETYPE', '(unset)')}")
    print(f"median of {REPEAT} timings of up to {NUMBER} calls each\n")


def print_single(q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> None:
    """The single-call table."""
    head = (f"{'function':<26}{'ours us':>9}  {'rtb call':<22}{'rtb us':>9}{'ours/rtb':>9}  "
            f"{'pinocchio call':<27}{'pin us':>9}{'ours/pin':>9}  target")
    print(head)
    print("-" * len(head))
    for row in rows(q, qd, qdd):
        t = per_call_us(row.ours)
        t_rtb = per_call_us(row.rtb[1]) if row.rtb else None
        t_pin = per_call_us(row.pin[1]) if row.pin else None
        print(f"{row.name:<26}{t:9.2f}  {row.rtb[0] if row.rtb else '-':<22}{fmt(t_rtb)}"
              f"{fmt(None if t_rtb is None else t / t_rtb)}  "
              f"{row.pin[0] if row.pin else '-':<27}{fmt(t_pin)}"
              f"{fmt(None if t_pin is None else t / t_pin)}  "
              f"{row.target} {verdict(row.met(t, t_rtb, t_pin))}")


def print_batch(rng: np.random.Generator) -> None:
    """Per-state time of the batch call vs. a Python loop of single calls, N = N_BATCH."""
    Q, QD, QDD = (np.array(x) for x in zip(*(random_state(rng) for _ in range(N_BATCH)),
                                           strict=True))
    cases: list[tuple[str, Call, Call]] = [
        ("fkine", lambda: ours.fkine(Q), lambda: [ours.fkine(x) for x in Q]),
        ("jacobian", lambda: ours.jacobian(Q), lambda: [ours.jacobian(x) for x in Q]),
        ("gravity", lambda: ours.gravity(Q), lambda: [ours.gravity(x) for x in Q]),
        ("inertia", lambda: ours.inertia(Q), lambda: [ours.inertia(x) for x in Q]),
        ("rne", lambda: ours.rne(Q, QD, QDD),
         lambda: [ours.rne(*s) for s in zip(Q, QD, QDD, strict=True)]),
    ]
    print(f"\nbatch at N = {N_BATCH} (per state)")
    head = f"{'function':<10}{'batch us':>10}{'loop us':>10}{'speed-up':>10}  target"
    print(head)
    print("-" * len(head))
    for name, batch, loop in cases:
        t_batch = per_call_us(batch, number=20) / N_BATCH
        t_loop = per_call_us(loop, number=3) / N_BATCH
        speedup = t_loop / t_batch
        print(f"{name:<10}{t_batch:10.3f}{t_loop:10.3f}{speedup:9.1f}x  >= 20x "
              f"{verdict(speedup >= 20)}")


def main() -> None:
    """Print the machine, the single-call table and the batch table."""
    rng = np.random.default_rng(SEED)
    print_machine()
    print_single(*random_state(rng))
    print_batch(rng)


if __name__ == "__main__":
    main()
