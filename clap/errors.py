"""Errors that reach a user as one clear line.

Anything raised as ``ClapError`` is an expected failure (bad input, bad
configuration, missing file); the CLI prints its message without a traceback.
Anything else is a bug and keeps its traceback.
"""


class ClapError(Exception):
    """An expected failure whose message names the file, item and expectation."""


class CatalogError(ClapError):
    """The catalog refused an operation (unknown dataset, undeclared column, ...)."""


class InputFormatError(ClapError):
    """An input file does not match the format it claims to be in."""
