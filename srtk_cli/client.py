"""The client side of the daemon's socket: connect, check the version, request, stream.

`Client` is a thin translator from calls to protocol messages; every failure is an SrtkError
whose message says what is wrong and what to do. `start_daemon` launches a detached daemon and
returns once it accepts connections; `ensure_daemon` does so only when none is running.
"""

from __future__ import annotations

import itertools
import os
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from types import TracebackType
from typing import Any

from srtk_cli import __version__, paths
from srtk_cli.protocol import (
    ERRORS,
    PROTOCOL_VERSION,
    Connection,
    SrtkError,
    raise_for_error,
    request,
)

DAEMON_LOG = "daemon.log"


class Client:
    """A connection to the daemon, opened with the `hello` exchange.

    `timeout` bounds each wait for a message from the daemon (a streamed run sends progress
    several times a second, so a long run never waits that long). `hello` holds the daemon's
    hello reply (its pid, backend, version).
    """

    def __init__(self, socket_path: Path | None = None, timeout: float | None = 30.0) -> None:
        self.path = socket_path or paths.socket_path()
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        sock.settimeout(timeout)
        try:
            sock.connect(os.fspath(self.path))
        except FileNotFoundError:
            sock.close()
            raise SrtkError(
                "no_daemon", f"no daemon is running (no socket {self.path}): srtk daemon start"
            ) from None
        except ConnectionRefusedError:
            sock.close()
            raise SrtkError(
                "no_daemon",
                f"no daemon is listening on {self.path} (connection refused: a stale socket "
                "of a daemon that died); srtk daemon start replaces it",
            ) from None
        except PermissionError:
            sock.close()
            raise SrtkError("permission", f"permission denied on socket {self.path}") from None
        self._conn = Connection(sock)
        self._ids = itertools.count(1)
        try:
            self.hello = self._hello()
        except BaseException:
            self.close()
            raise

    def _hello(self) -> dict[str, Any]:
        try:
            reply = self.request("hello", {"version": PROTOCOL_VERSION, "client": __version__})
        except SrtkError as err:
            if err.code == "version_mismatch":
                raise SrtkError("version_mismatch", f"{err.message}; {_RESTART_HINT}") from None
            raise
        if reply.get("version") != PROTOCOL_VERSION:
            raise SrtkError(
                "version_mismatch",
                f"the daemon speaks protocol version {reply.get('version')}, this client "
                f"{PROTOCOL_VERSION}; {_RESTART_HINT}",
            )
        return reply

    def stream(self, cmd: str, args: dict[str, Any] | None = None) -> Iterator[dict[str, Any]]:
        """Send a request; yield each streamed event, then the final reply (it has "ok").

        Raises SrtkError if the reply is an error or the connection fails.
        """
        rid = next(self._ids)
        try:
            self._conn.send(request(rid, cmd, args))
            while True:
                msg = self._conn.recv()
                if msg.get("id") not in (rid, None):
                    continue  # a late message of an earlier, abandoned request
                if "event" in msg and "ok" not in msg:
                    yield msg
                    continue
                yield raise_for_error(msg)
                return
        except TimeoutError:
            raise SrtkError("timeout", f"no answer from the daemon to {cmd!r}") from None
        except OSError as exc:  # PeerClosedError included
            raise SrtkError("disconnected", f"the daemon closed the connection ({exc})") from None

    def request(self, cmd: str, args: dict[str, Any] | None = None) -> dict[str, Any]:
        """Send a request and return its final reply, discarding streamed events."""
        *_, final = self.stream(cmd, args)
        return final

    def close(self) -> None:
        """Close the connection (a run waited on by this client then holds)."""
        self._conn.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


_RESTART_HINT = "restart the daemon with: srtk daemon stop && srtk daemon start"


def start_daemon(
    backend: str = "sim", calibration: Path | None = None, timeout: float = 60.0
) -> dict[str, Any]:
    """Start a detached daemon and return its hello reply once it accepts connections.

    Raises SrtkError("already_running") if a daemon answers on the socket (or wins a race to
    start), and an error quoting the daemon's own output if it fails to start. The daemon's
    output goes to `daemon.log` in the log directory.
    """
    sock = paths.socket_path()
    try:
        with Client(sock) as running:
            pid = running.hello.get("pid")
            raise SrtkError("already_running", f"a daemon is already running (pid {pid}) on {sock}")
    except SrtkError as err:
        if err.code != "no_daemon":
            raise
    log_path = paths.log_dir() / DAEMON_LOG
    log_path.parent.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, "-m", "srtk_cli.cli", "daemon", "start", "--foreground"]
    cmd += ["--backend", backend]
    if calibration is not None:
        cmd += ["--calibration", os.fspath(Path(calibration).absolute())]
    with open(log_path, "ab") as log:
        offset = log.tell()
        proc = subprocess.Popen(
            cmd, stdin=subprocess.DEVNULL, stdout=log, stderr=log, start_new_session=True
        )
    deadline = time.monotonic() + timeout
    while True:
        status = proc.poll()
        try:
            with Client(sock, timeout=timeout) as started:
                if started.hello.get("pid") == proc.pid:
                    return started.hello
        except SrtkError as err:
            if err.code != "no_daemon":
                raise
        if status is not None:
            output = _read_from(log_path, offset) or f"see {log_path}"
            code = next((k.code for k in ERRORS.values() if k.exit_code == status), "internal")
            raise SrtkError(code, f"the daemon did not start (exit status {status}):\n{output}")
        if time.monotonic() > deadline:
            raise SrtkError(
                "timeout",
                f"the daemon (pid {proc.pid}) did not accept connections within {timeout:g} s; "
                f"see {log_path}",
            )
        time.sleep(0.05)


def ensure_daemon(timeout: float = 60.0) -> Client:
    """A client of the running daemon; start the simulated one first if none runs."""
    try:
        return Client()
    except SrtkError as err:
        if err.code != "no_daemon":
            raise
    try:
        hello = start_daemon(timeout=timeout)
        print(
            f"srtk: no daemon was running; started the simulated arm (pid {hello['pid']})",
            file=sys.stderr,
        )
    except SrtkError as err:
        if err.code != "already_running":
            raise
        # Another client started one at the same moment: wait for it to accept connections.
        deadline = time.monotonic() + timeout
        while True:
            try:
                return Client()
            except SrtkError as retry:
                if retry.code != "no_daemon" or time.monotonic() > deadline:
                    raise
            time.sleep(0.05)
    return Client()


def _read_from(path: Path, offset: int) -> str:
    with open(path, "rb") as f:
        f.seek(offset)
        return f.read().decode(errors="replace").strip()
