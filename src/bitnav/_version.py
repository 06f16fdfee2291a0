"""The package version, kept apart so that low layers can stamp it into files."""

__version__ = "0.2.0"
