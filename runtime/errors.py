"""Errors of the runtime's commands that the CLI turns into one line and exit code 2."""
from __future__ import annotations


class CommandError(ValueError):
    """Bad input to a command (a missing file, an unknown scene, an out-of-range option): the
    message is one line naming what is wrong and where."""
