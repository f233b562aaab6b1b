"""`python -m srtk_cli.cli`: the same as the `srtk` command."""

from srtk_cli.cli import main

if __name__ == "__main__":
    main(prog_name="srtk")
