"""The package's version, one place for the package, its metadata and the CLI."""

__version__ = "0.1.0"
