"""The interface between the loop and an arm: the simulated one or a hardware link."""

from __future__ import annotations

import numpy as np

from srtk_cli.types import Signals


class Backend:
    """An arm as the loop sees it: read its sensors, write its amplifier command.

    `read` and `write` are called once per cycle on the loop's critical path: no blocking I/O
    beyond the arm's own link, no allocation-heavy work.
    """

    name: str = "base"

    def read(self) -> Signals:
        """Sample the sensors (the paper's Input section)."""
        raise NotImplementedError

    def write(self, dac_volts: np.ndarray) -> None:
        """Send the amplifier command, volts per joint (6,), already saturated by safety."""
        raise NotImplementedError

    def set_power(self, on: bool) -> None:
        """Switch arm power; power off disables the amplifiers and engages the brakes."""
        raise NotImplementedError

    def truth(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The true joint state (q, qd) of a simulated arm; None for a real one."""
        return None

    def close(self) -> None:
        """Power off with brakes on and release the link."""
        self.set_power(False)
