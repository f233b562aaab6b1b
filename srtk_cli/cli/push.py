"""`srtk push`: the simulated arm's hand, a known force or joint torque for a given time."""

from __future__ import annotations

import json

import click

from srtk_cli.cli.run_mode import NUMBER, POSITIVE, json_option
from srtk_cli.client import ensure_daemon


@click.command()
@click.option(
    "--force", type=NUMBER, nargs=3, metavar="FX FY FZ",
    help="Push at the wrist centre with this force, N, in the base frame (x, y, z).",
)
@click.option(
    "--joint", type=click.IntRange(1, 6), metavar="J", help="Twist joint J (1-6), with --torque."
)
@click.option("--torque", type=NUMBER, metavar="T", help="The torque on joint J, N m.")
@click.option(
    "--for", "duration", type=POSITIVE, default=0.5, show_default=True, metavar="SECONDS",
    help="How long the push lasts (simulated time).",
)
@json_option
def push(
    force: tuple[float, float, float] | None,
    joint: int | None,
    torque: float | None,
    duration: float,
    as_json: bool,
) -> None:
    """Push the simulated arm, as a hand would: --force FX FY FZ, or --joint J --torque T.

    Works whatever mode runs (it is the user's hand, not a motion command): in zero-g the arm
    moves and then floats where it stopped; a holding or moving arm resists. Only the
    simulated arm has this hand.
    """
    if not force and joint is None and torque is None:
        raise click.UsageError("give --force FX FY FZ, or --joint J --torque T")
    if force and (joint is not None or torque is not None):
        raise click.UsageError("--force and --joint/--torque are exclusive: give one push")
    if not force and (joint is None or torque is None):
        raise click.UsageError("--joint and --torque go together")
    if force:
        args = {"force": list(force), "duration": duration}
        what = f"force ({', '.join(f'{f:g}' for f in force)}) N at the wrist centre"
    else:
        tau = [0.0] * 6
        tau[joint - 1] = torque
        args = {"joint_torque": tau, "duration": duration}
        what = f"torque {torque:g} N m on joint {joint}"
    with ensure_daemon() as client:
        reply = client.request("push", args)
    if as_json:
        click.echo(json.dumps({k: v for k, v in reply.items() if k not in ("id", "ok")}))
        return
    click.echo(f"pushing the simulated arm: {what} for {duration:g} s (mode {reply['mode']})")
    if not reply["power"]:
        click.echo("arm power is off: the brakes hold the arm against the push")
