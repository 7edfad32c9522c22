"""The version of kitejax (bottom layer: the package and the command line read it)."""

__version__ = "0.1.0"
