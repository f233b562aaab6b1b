"""Write the man pages in man/ from the click commands themselves, so they never drift.

    python tools/make_manpages.py          # (re)write man/srtk.1 and man/srtk-<command>.1
    python tools/make_manpages.py --check  # exit 1 if a page is missing or out of date

One page for `srtk` (the command list) and one per subcommand (with a group's own
subcommands, e.g. `srtk daemon start`, in its page). `man/srtk-log.5` (the log schema) is
written by hand and left alone.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import click

from srtk_cli import __version__
from srtk_cli.cli import COMMANDS, main

MAN_DIR = Path(__file__).resolve().parent.parent / "man"
DATE = "2026"  # pages carry the year only, so regenerating does not churn them


def _roff(text: str) -> str:
    """Escape text for roff: backslashes, leading dots and apostrophes, hyphens."""
    out = []
    for line in text.replace("\\", "\\e").replace("-", "\\-").splitlines():
        out.append("\\&" + line if line[:1] in (".", "'") else line)
    return "\n".join(out)


def _paragraphs(text: str) -> str:
    """click help text (blank-line separated paragraphs) as roff paragraphs."""
    paras = [p.strip() for p in (text or "").split("\n\n") if p.strip()]
    return "\n.PP\n".join(_roff(" ".join(p.split())) for p in paras)


def _options(cmd: click.Command, ctx: click.Context) -> list[str]:
    lines: list[str] = []
    for param in cmd.get_params(ctx):
        # Arguments are in the synopsis; only options get a paragraph (click 8.5 also gives
        # arguments a help record, click 8.4 does not).
        record = param.get_help_record(ctx) if isinstance(param, click.Option) else None
        if record is None:
            continue
        names, help_text = record
        lines += [".TP", f".B {_roff(names)}", _roff(" ".join(help_text.split())) or "."]
    return lines


def _section(cmd: click.Command, path: str, parent: click.Context | None) -> list[str]:
    # A context made as the shell makes it: the group's context_settings (-h as well as --help)
    # reach every subcommand through its parent.
    settings = cmd.context_settings if parent is None else {}
    ctx = click.Context(cmd, info_name=path.split()[-1], parent=parent, **settings)
    usage = " ".join(cmd.collect_usage_pieces(ctx))
    lines = [".SH SYNOPSIS", f".B {_roff(path)}", _roff(usage), ".SH DESCRIPTION"]
    lines.append(_paragraphs(cmd.help or cmd.short_help or ""))
    options = _options(cmd, ctx)
    if options:
        lines += [".SH OPTIONS", *options]
    if isinstance(cmd, click.Group):
        for name in cmd.list_commands(ctx):
            sub = cmd.get_command(ctx, name)
            if sub is None:
                continue
            sub_ctx = click.Context(sub, info_name=name, parent=ctx)
            lines += [
                f".SH {_roff(f'{path} {name}'.upper())}",
                f".B {_roff(f'{path} {name}')}",
                _roff(" ".join(sub.collect_usage_pieces(sub_ctx))),
                ".PP",
                _paragraphs(sub.help or sub.short_help or ""),
                *_options(sub, sub_ctx),
            ]
    return lines


def _header(name: str, summary: str) -> list[str]:
    return [
        f'.TH {name.upper()} 1 "{DATE}" "srtk {__version__}" "srtk manual"',
        ".SH NAME",
        f"{_roff(name)} \\- {_roff(summary)}",
    ]


def pages() -> dict[str, str]:
    """Every generated page: file name -> roff text."""
    root = click.Context(main, info_name="srtk", **main.context_settings)
    out: dict[str, str] = {}
    listing = [".SH COMMANDS"]
    for name, (_, summary) in sorted(COMMANDS.items()):
        cmd = main.get_command(root, name)
        assert cmd is not None, name
        lines = _header(f"srtk-{name}", summary) + _section(cmd, f"srtk {name}", root)
        lines += [".SH SEE ALSO", ".BR srtk (1)"]
        out[f"srtk-{name}.1"] = "\n".join(lines) + "\n"
        listing += [".TP", f".BR srtk\\-{_roff(name)} (1)", _roff(summary)]
    top = _header("srtk", "simulate and control the PUMA 560 arm") + _section(main, "srtk", None)
    top += [*listing, ".SH FILES", ".TP", ".BR srtk\\-log (5)", "the HDF5 run log schema"]
    out["srtk.1"] = "\n".join(top) + "\n"
    return out


def run(argv: list[str] | None = None) -> int:
    """Write the pages, or with --check report those missing or out of date."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="only check, write nothing")
    args = parser.parse_args(argv)
    stale = []
    for name, text in pages().items():
        path = MAN_DIR / name
        if path.exists() and path.read_text() == text:
            continue
        stale.append(name)
        if not args.check:
            path.write_text(text)
    if args.check and stale:
        print("out of date (run python tools/make_manpages.py): " + ", ".join(stale))
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(run())
