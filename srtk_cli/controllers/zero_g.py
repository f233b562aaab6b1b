"""Zero gravity: the arm floats so it can be positioned by hand (paper section 3.2)."""

from __future__ import annotations

import math
from typing import Any

from srtk_cli.controllers.base import Controller
from srtk_cli.puma560 import gravity
from srtk_cli.types import ArmState, ControlOutput


class ZeroG(Controller):
    """Gravity compensation only; done after `duration` seconds when one is given."""

    mode = "zero-g"
    requires_calibration = False

    def __init__(self, duration: float | None = None) -> None:
        if duration is not None and not (math.isfinite(duration) and duration > 0):
            raise ValueError(f"zero-g: duration must be positive seconds, got {duration!r}")
        self.duration = duration
        self._elapsed = 0.0

    def update(self, state: ArmState, t: float) -> ControlOutput:
        """tau = G(q)."""
        self._elapsed = t
        done = self.duration is not None and t >= self.duration
        return ControlOutput(gravity(state.q), done=done)  # eq. (4)

    def summary(self) -> dict[str, Any]:
        """How long the arm floated."""
        return {"duration": self._elapsed}
