"""The package's version, in a module of its own so that any module may read it without importing
the package's ``__init__`` (no arrow back up the tiers)."""

__version__ = "0.1.0"
