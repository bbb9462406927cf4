"""The package's version, as ``commsched.__version__`` gives it."""

__version__ = "0.1.0"
