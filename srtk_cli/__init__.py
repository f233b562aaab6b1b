"""srtk: simulation and control of the PUMA 560 arm from the command line."""

__version__ = "0.1.0"
