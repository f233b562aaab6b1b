"""`srtk plot LOG`: draw a run log's tracking and timing figures to image files."""

from __future__ import annotations

from pathlib import Path

import click

from srtk_cli.protocol import SrtkError

CHOICES = ("tracking", "timing", "all")


def _targets(log: Path, output: Path | None, names: list[str]) -> dict[str, Path]:
    """The file of each figure: -o as given for one figure, -o with '-<figure>' before its
    extension for several, else '<log stem>-<figure>.png' beside the log."""
    if output is None:
        return {name: log.with_name(f"{log.stem}-{name}.png") for name in names}
    if len(names) == 1:
        return {names[0]: output}
    return {name: output.with_name(f"{output.stem}-{name}{output.suffix}") for name in names}


@click.command("plot")
@click.argument("log", type=click.Path(path_type=Path))
@click.option(
    "-o",
    "--output",
    type=click.Path(path_type=Path),
    help="Figure file; PNG, PDF or SVG by its extension. With --figure all, each figure's "
    "name is added before the extension.",
)
@click.option(
    "--figure",
    "which",
    type=click.Choice(CHOICES),
    default="all",
    show_default=True,
    help="tracking: measured and desired joint angles and their error; timing: histograms "
    "of cycle lateness and compute time.",
)
def plot(log: Path, output: Path | None, which: str) -> None:
    """Draw the figures of the run log LOG (HDF5), also while the run is still writing it.

    Without -o, writes LOG-STEM-FIGURE.png beside the log. Prints each file written.
    """
    import matplotlib

    matplotlib.use("Agg")  # headless: never a window, whatever MPLBACKEND says

    from srtk_cli import plots

    names = list(plots.FIGURES) if which == "all" else [which]
    targets = _targets(log, output, names)
    try:
        if output is not None:  # checked before anything is drawn
            if output.is_dir():
                raise ValueError(f"{output}: is a directory; -o names a .png, .pdf or .svg file")
            plots.output_format(output)
        for path in targets.values():
            if not path.parent.is_dir():
                raise ValueError(f"{path}: directory {path.parent} does not exist")
        with plots.open_log(log) as data:  # draw every figure before writing any
            figures = {name: plots.FIGURES[name](data) for name in names}
        for name, fig in figures.items():
            click.echo(plots.save(fig, targets[name]))
    except (ValueError, OSError) as exc:
        raise SrtkError("bad_request", str(exc)) from None
