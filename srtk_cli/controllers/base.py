"""The one interface every operating mode implements (the paper's Computation section)."""

from __future__ import annotations

from typing import Any, ClassVar

from srtk_cli.types import ArmState, ControlOutput


class Controller:
    """A control law: one `update` call per 1 ms cycle, inside the loop process.

    Subclasses set `mode` and implement `update`. `t` is the time in seconds since this
    controller became active. A motion ends by returning `done=True`; the loop then holds the
    last desired position. Controllers are built in the daemon process and sent pickled to the
    loop, so keep their state plain (numbers and numpy arrays) and do no I/O in `update`.
    """

    mode: ClassVar[str] = "base"
    requires_calibration: ClassVar[bool] = True

    def update(self, state: ArmState, t: float) -> ControlOutput:
        """Return the torque command for this cycle."""
        raise NotImplementedError

    def summary(self) -> dict[str, Any]:
        """Results to report when the run ends (JSON-serialisable); empty by default."""
        return {}
