"""`srtk power on|off`, `srtk stop`, `srtk estop`: arm power and stopping motion."""

from __future__ import annotations

import json
from typing import Any

import click

from srtk_cli.client import ensure_daemon

_JSON = click.option("--json", "as_json", is_flag=True, help="Print the daemon's reply as JSON.")


def _request(cmd: str, args: dict[str, Any] | None = None) -> dict[str, Any]:
    with ensure_daemon() as client:
        return client.request(cmd, args)


def _report(reply: dict[str, Any], as_json: bool, text: str) -> None:
    if as_json:
        reply = {k: v for k, v in reply.items() if k not in ("id", "ok")}
        click.echo(json.dumps(reply))
    else:
        click.echo(text)


def _state(reply: dict[str, Any]) -> str:
    power = "on" if reply["power"] else "off"
    brakes = "set" if reply["brakes"] else "released"
    return f"arm power {power}, brakes {brakes}, mode {reply['mode']}"


@click.command()
@click.argument("state", type=click.Choice(["on", "off"]))
@_JSON
def power(state: str, as_json: bool) -> None:
    """Switch arm power on or off.

    On releases the brakes and holds the arm where it is; off ends any motion, disables the
    amplifiers and sets the brakes, which hold each joint in place.
    """
    reply = _request("power", {"on": state == "on"})
    _report(reply, as_json, _state(reply))


@click.command()
@_JSON
def stop(as_json: bool) -> None:
    """End the current motion now and hold the arm where it is (power stays on)."""
    reply = _request("stop")
    run = reply.get("stopped")
    text = f"stopped run {run['id']} ({run['mode']})" if run else "no motion was running"
    _report(reply, as_json, f"{text}; {_state(reply)}")


@click.command()
@_JSON
def estop(as_json: bool) -> None:
    """Emergency stop: cut arm power at once and set the brakes, whatever is running."""
    reply = _request("estop")
    _report(reply, as_json, f"emergency stop: {_state(reply)}")
