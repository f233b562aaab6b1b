"""The `srtk` command line: lazy subcommands, help, exit codes, and the daemon, status, power,
stop and estop commands run as real processes against a real daemon."""

from __future__ import annotations

import json
import os
import pty
import select
import signal
import subprocess
import sys

import pytest
from click.testing import CliRunner
from conftest import TIMEOUT, isolated_env, pid_alive, read_json, srtk, wait_until

from srtk_cli import __version__
from srtk_cli.cli import COMMANDS, main
from srtk_cli.client import Client
from srtk_cli.protocol import ERRORS, SrtkError

HELP_PROBE = """
import json, sys
from srtk_cli.cli import main
try:
    main(["--help"], prog_name="srtk")
except SystemExit:
    pass
print(json.dumps(sorted(sys.modules)))
"""


def test_help_lists_every_command_without_importing_any(tmp_path):
    result = subprocess.run(
        [sys.executable, "-c", HELP_PROBE], capture_output=True, text=True, timeout=TIMEOUT,
        env=isolated_env(tmp_path),
    )
    assert result.returncode == 0, result.stderr
    *help_lines, modules_line = result.stdout.strip().splitlines()
    text = "\n".join(help_lines)
    for name, (_, short_help) in COMMANDS.items():
        assert name in text and short_help in text, name
    loaded = {m.split(".")[0] for m in json.loads(modules_line)}
    assert not loaded & {"numpy", "scipy", "h5py", "matplotlib", "rich"}
    assert not [m for m in json.loads(modules_line) if m.startswith("srtk_cli.cli.")]


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_every_subcommand_resolves_and_has_help(name):
    result = CliRunner().invoke(main, [name, "--help"], prog_name="srtk")
    assert result.exit_code == 0, result.output
    assert f"Usage: srtk {name}" in result.output


def test_version_and_usage_errors():
    runner = CliRunner()
    result = runner.invoke(main, ["--version"], prog_name="srtk")
    assert (result.exit_code, result.output.strip()) == (0, f"srtk, version {__version__}")
    result = runner.invoke(main, ["teleport"], prog_name="srtk")
    assert result.exit_code == ERRORS["bad_request"].exit_code  # click's usage error, 2
    assert "No such command 'teleport'" in result.output
    result = runner.invoke(main, ["power", "maybe"], prog_name="srtk")
    assert result.exit_code == 2 and "'maybe' is not one of 'on', 'off'" in result.output


def test_status_json(daemon):
    st = read_json(daemon.cli("status", "--json"))
    assert st["pid"] == daemon.pid and st["backend"] == "sim"
    assert {"power", "brakes", "calibrated", "mode", "q_deg", "x_m", "tau", "events", "loop",
            "realtime", "run"} <= set(st)


def test_status_table(daemon):
    result = daemon.cli("status")
    assert result.returncode == 0, result.stderr
    for word in ("backend", "power", "brakes", "calibrated", "mode", "q (deg)", "tau (N m)",
                 "wrist centre", "late", "compute", str(daemon.pid)):
        assert word in result.stdout, word


def test_power_stop_and_estop(daemon):
    result = daemon.cli("power", "on")
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "arm power on, brakes released, mode hold"
    started = daemon.request("run", {"mode": "zero-g", "wait": False})
    result = daemon.cli("stop")
    assert result.stdout.strip() == (
        f"stopped run {started['run_id']} (zero-g); arm power on, brakes released, mode hold"
    )
    assert read_json(daemon.cli("stop", "--json"))["stopped"] is None
    result = daemon.cli("estop")
    assert result.stdout.strip() == "emergency stop: arm power off, brakes set, mode hold"
    assert daemon.status()["power"] is False
    assert read_json(daemon.cli("power", "off", "--json")) == {
        "power": False, "brakes": True, "mode": "hold",
    }


def test_status_watch_json_until_ctrl_c(daemon):
    proc = subprocess.Popen(
        [sys.executable, "-m", "srtk_cli.cli", "status", "--watch", "--json"],
        env=daemon.env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        times = [json.loads(proc.stdout.readline())["t"] for _ in range(3)]
        assert times == sorted(times) and times[0] < times[-1]
        proc.send_signal(signal.SIGINT)
        assert proc.wait(TIMEOUT) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.stdout.close()
        proc.stderr.close()


def test_status_watch_draws_a_live_view_on_a_terminal(daemon):
    master, slave = pty.openpty()
    proc = subprocess.Popen(
        [sys.executable, "-m", "srtk_cli.cli", "status", "--watch"],
        env=daemon.env | {"COLUMNS": "120", "LINES": "60"}, stdin=slave, stdout=slave,
        stderr=slave,
    )
    os.close(slave)
    seen = b""

    def drawn_twice() -> bool:
        nonlocal seen
        while select.select([master], [], [], 0.05)[0]:
            seen += os.read(master, 65536)
        return seen.count(b"brakes") >= 2  # the view was redrawn

    try:
        wait_until(drawn_twice, what="two frames of the live view")
        proc.send_signal(signal.SIGINT)
        assert proc.wait(TIMEOUT) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
        os.close(master)


def test_without_a_daemon(tmp_path):
    env = isolated_env(tmp_path)
    result = srtk(env, "daemon", "stop")
    assert result.returncode == ERRORS["no_daemon"].exit_code
    assert result.stderr.startswith("srtk: no daemon is running")
    # A command that needs the daemon starts the simulated arm, and says so.
    result = srtk(env, "status", "--json")
    try:
        assert result.returncode == 0, result.stderr
        pid = json.loads(result.stdout)["pid"]
        assert result.stderr == (
            f"srtk: no daemon was running; started the simulated arm (pid {pid})\n"
        )
        result = srtk(env, "status", "--json")  # the next one just uses it
        assert result.stderr == "" and json.loads(result.stdout)["pid"] == pid
    finally:
        assert srtk(env, "daemon", "stop").returncode == 0
    assert not pid_alive(pid)


def test_daemon_start_checks_its_options(tmp_path):
    env = isolated_env(tmp_path)
    result = srtk(env, "daemon", "start", "--calibration", str(tmp_path / "absent.toml"))
    assert result.returncode == 2 and "does not exist" in result.stderr
    result = srtk(env, "daemon", "start", "--backend", "warp")
    assert result.returncode == ERRORS["bad_request"].exit_code
    assert "unknown backend 'warp' (known: sim)" in result.stderr
    with pytest.raises(SrtkError, match="no daemon"):
        Client(tmp_path / "run" / "srtk.sock")


def test_foreground_daemon_stops_cleanly_on_ctrl_c(tmp_path):
    env = isolated_env(tmp_path)
    proc = subprocess.Popen(
        [sys.executable, "-m", "srtk_cli.cli", "daemon", "start", "--foreground"],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        start_new_session=True,  # its own process group, as at a terminal
    )
    sock = tmp_path / "run" / "srtk.sock"

    def connect() -> dict | None:
        try:
            with Client(sock, timeout=TIMEOUT) as c:
                return c.request("status")
        except SrtkError:
            return None

    try:
        st = wait_until(connect, what="the foreground daemon")
        assert st["pid"] == proc.pid
        os.killpg(proc.pid, signal.SIGINT)  # Ctrl-C reaches the daemon and its loop
        _, err = proc.communicate(timeout=TIMEOUT)
        assert proc.returncode == 0, err
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.communicate()
    assert "real-time sched_fifo:" in err and "stopping: signal SIGINT" in err
    assert not sock.exists() and not (tmp_path / "run" / "srtk.pid").exists()
    wait_until(lambda: not pid_alive(st["loop_pid"]), what="the loop to exit")
