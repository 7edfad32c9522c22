"""The `kitejax` command line: argument parsing and commands, each a thin layer over the
Python API."""

from ._main import main as main
