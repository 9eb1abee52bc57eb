"""Errors raised for bad input: a map file, a config, a checkpoint, an argument.

Every entry point turns :class:`InputError` into one line on stderr and exit code 2.
The message names the problem and, where there is one, the fix.
"""

from __future__ import annotations


class InputError(ValueError):
    """Bad user input (file, config, argument, message). One line, names problem and fix."""


def require(cond: bool, message: str) -> None:
    """Raise :class:`InputError` with ``message`` unless ``cond`` holds."""
    if not cond:
        raise InputError(message)
