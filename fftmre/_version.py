"""The package version (a leaf module: the writers read it without importing the package)."""

__version__ = "0.1.0"
