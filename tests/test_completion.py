"""Shell completion comes from click and must know the lazily loaded commands."""

from __future__ import annotations

import os
import subprocess
import sys


def _complete(words: str, cword: int) -> list[str]:
    env = {
        **os.environ,
        "COMP_WORDS": words,
        "COMP_CWORD": str(cword),
        "_SRTK_COMPLETE": "bash_complete",
    }
    out = subprocess.run(
        [sys.executable, "-c", "from srtk_cli.cli import main; main(prog_name='srtk')"],
        env=env, capture_output=True, text=True, timeout=60,
    )
    return [line.split(",", 1)[1] for line in out.stdout.splitlines() if "," in line]


def test_completes_command_names() -> None:
    assert _complete("srtk st", 1) == ["status", "stop"]


def test_completes_a_group_subcommand_and_options() -> None:
    assert _complete("srtk daemon st", 2) == ["start", "stop"]
    assert "--json" in _complete("srtk status --", 2)
