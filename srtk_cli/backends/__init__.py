"""Arm backends: a registry from backend name to class, and `make_backend`."""

from __future__ import annotations

from typing import Any

from srtk_cli.backends.base import Backend
from srtk_cli.backends.sim import SimArm
from srtk_cli.calibration import ArmConstants

BACKENDS: dict[str, type[Backend]] = {
    SimArm.name: SimArm,
}


def make_backend(name: str, constants: ArmConstants, **options: Any) -> Backend:
    """Build the backend called `name` for the arm described by `constants`."""
    try:
        cls = BACKENDS[name]
    except KeyError:
        raise ValueError(
            f"unknown backend {name!r}; available: {', '.join(sorted(BACKENDS))}"
        ) from None
    try:
        return cls(constants, **options)
    except TypeError as exc:
        raise ValueError(f"backend {name!r}: bad options {sorted(options)}: {exc}") from None


__all__ = ["BACKENDS", "Backend", "make_backend"]
