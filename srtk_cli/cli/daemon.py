"""`srtk daemon start|stop`: run the daemon that owns the arm, or stop it cleanly."""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import click

from srtk_cli.paths import pid_path
from srtk_cli.protocol import SrtkError


@click.group()
def daemon() -> None:
    """Start or stop the daemon that owns the arm (one daemon per arm)."""


@daemon.command()
@click.option(
    "--backend", default="sim", show_default=True,
    help="The arm to drive: sim (the embedded simulated arm) or a hardware backend.",
)
@click.option(
    "--calibration", type=click.Path(exists=True, dir_okay=False, path_type=Path),
    help="Calibration constants file (TOML); default: the backend's own.",
)
@click.option(
    "--foreground", is_flag=True,
    help="Run in this process (output to stderr, Ctrl-C stops it) instead of detaching.",
)
@click.option("--json", "as_json", is_flag=True, help="Print the daemon's pid and socket as JSON.")
def start(backend: str, calibration: Path | None, foreground: bool, as_json: bool) -> None:
    """Start the daemon; return once it accepts connections.

    A second start while a daemon runs is refused; a stale socket left by a daemon that died
    is replaced. Detached, the daemon writes its output to daemon.log in the log directory.
    """
    if foreground:
        from srtk_cli.daemon import run_daemon

        sys.exit(run_daemon(backend=backend, calibration=calibration))
    from srtk_cli.client import start_daemon

    hello = start_daemon(backend=backend, calibration=calibration)
    if as_json:
        click.echo(json.dumps({k: hello[k] for k in ("pid", "backend", "socket", "version")}))
    else:
        click.echo(f"srtk daemon started (pid {hello['pid']}, backend {hello['backend']})")
        click.echo(f"socket: {hello['socket']}")


@daemon.command()
@click.option("--timeout", type=float, default=30.0, show_default=True, help="Seconds to wait.")
def stop(timeout: float) -> None:
    """Stop the daemon cleanly: motion ends, arm power off with brakes, logs closed."""
    from srtk_cli.client import Client

    with Client() as client:
        pid = client.hello["pid"]
        client.request("shutdown")
        path = client.path
    deadline = time.monotonic() + timeout
    while path.exists() or pid_path().exists() or process_alive(pid):
        if time.monotonic() > deadline:
            raise SrtkError("timeout", f"the daemon (pid {pid}) did not exit within {timeout:g} s")
        time.sleep(0.05)
    click.echo(f"srtk daemon stopped (pid {pid})")


def process_alive(pid: int) -> bool:
    """Whether a process still runs. A zombie waiting to be reaped does not, once its last
    thread has exited (the main thread turns zombie first, the others may linger a moment)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            zombie = f.read().rpartition(")")[2].split()[0] == "Z"
        return not zombie or len(os.listdir(f"/proc/{pid}/task")) > 1
    except FileNotFoundError:
        return False
