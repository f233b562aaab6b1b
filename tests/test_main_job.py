"""The README's main job, `sessions/first-steps.sh`, run exactly as written on a fresh machine
(isolated runtime, log and data directories, no daemon running, the installed `srtk` on PATH),
then once more on the daemon the first run left running."""

from __future__ import annotations

import os
import re
import subprocess
import sysconfig
from pathlib import Path

import numpy as np
from conftest import REPO, TIMEOUT, isolated_env, srtk

from srtk_cli.logger import open_log
from srtk_cli.puma560 import QR

SCRIPT = "sessions/first-steps.sh"
MODES = ["calibrate", "move-joint", "move-joint", "zero-g", "move-joint"]  # in the job's order


def _job(env: dict[str, str]) -> subprocess.CompletedProcess:
    return subprocess.run(
        [SCRIPT], cwd=REPO, env=env, capture_output=True, text=True, timeout=10 * TIMEOUT
    )


def test_the_main_job_runs_on_a_fresh_machine_and_again_on_its_daemon(tmp_path):
    env = isolated_env(tmp_path)
    env["PATH"] = os.pathsep.join([sysconfig.get_path("scripts"), env["PATH"]])
    try:
        first = _job(env)
        second = _job(env) if first.returncode == 0 else None
    finally:
        stopped = srtk(env, "daemon", "stop")
    assert first.returncode == 0, first.stderr + first.stdout
    assert "no daemon was running; started the simulated arm" in first.stderr
    assert stopped.returncode == 0, stopped.stderr  # the job left its daemon running
    assert second.returncode == 0, second.stderr + second.stdout
    assert "started the simulated arm" not in second.stderr
    for job in (first, second):
        _check_logs(job, tmp_path / "logs")


def _check_logs(job: subprocess.CompletedProcess, log_dir: Path) -> None:
    """The job printed its logs and their directory; each is a finished run of its step."""
    listing = job.stdout.split("The run logs of this job")[1]
    logs = re.findall(r"^  (/\S+\.h5)$", listing, re.MULTILINE)
    assert re.search(rf"^log directory: {re.escape(str(log_dir))}$", listing, re.MULTILINE)
    assert len(logs) == len(MODES)
    printed = re.findall(r"^log: (.+)$", job.stdout, re.MULTILINE)
    assert sorted(set(printed)) == sorted(logs)  # every log a step printed, once
    for path, mode in zip(logs, MODES, strict=True):
        with open_log(path) as f:
            assert (f.attrs["mode"], f.attrs["reason"]) == (mode, "done"), path
            assert len(f["t"]) > 0
            sim_q = f["sim/q"][:]
            events = f["events"][:]
        if mode == "zero-g":  # the push moved the floating arm
            assert b"push" in events["code"]
            assert np.degrees(np.abs(sim_q[-1] - sim_q[0])).max() > 1.0
    # the job ends back at READY
    np.testing.assert_allclose(np.degrees(sim_q[-1]), np.degrees(QR), rtol=0, atol=0.05)
