"""The package version (one place: the package, checkpoints and run folders read it)."""

__version__ = "0.1.0"
