"""The man pages in man/ are generated from the click commands and must be current."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from srtk_cli.cli import COMMANDS

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tools"))
import make_manpages  # noqa: E402


def test_every_command_has_a_current_page() -> None:
    pages = make_manpages.pages()
    assert set(pages) == {"srtk.1", *(f"srtk-{name}.1" for name in COMMANDS)}
    stale = [n for n, text in pages.items() if (ROOT / "man" / n).read_text() != text]
    assert not stale, f"run python tools/make_manpages.py: {stale}"


def test_pages_name_every_option_of_their_command() -> None:
    pages = make_manpages.pages()
    for name in COMMANDS:
        cmd = make_manpages.main.get_command(None, name)  # type: ignore[arg-type]
        for param in cmd.params:
            for opt in getattr(param, "opts", []):
                if opt.startswith("--"):
                    assert opt.replace("-", "\\-") in pages[f"srtk-{name}.1"], (name, opt)


@pytest.mark.skipif(shutil.which("groff") is None, reason="groff is not installed")
def test_pages_render_without_warnings() -> None:
    for page in sorted((ROOT / "man").glob("srtk*.[15]")):
        run = subprocess.run(
            ["groff", "-man", "-ww", "-Tutf8", str(page)], capture_output=True, text=True
        )
        assert run.returncode == 0 and not run.stderr, (page.name, run.stderr)
