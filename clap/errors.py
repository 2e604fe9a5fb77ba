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


class DiskFull(ClapError):
    """A write found no space left (ENOSPC, or a quota): names the path and what was being written."""


# no space, or over a quota: not worth an immediate retry, unlike other I/O failures
_FULL_ERRNOS = (28, 122)  # ENOSPC, EDQUOT


def is_disk_full(exc: BaseException) -> bool:
    """An OSError with ENOSPC/EDQUOT, or delta-rs's error that carries one in its text."""
    if isinstance(exc, OSError) and exc.errno in _FULL_ERRNOS:
        return True
    text = str(exc)
    return "No space left on device" in text or "os error 28" in text or "Disk quota exceeded" in text


def disk_full(path: object, what: str) -> DiskFull:
    return DiskFull(f"no space left on the device of {path} while writing {what}; nothing was committed. Free "
                    "space there and run the same command again: finished work comes from the cache")
