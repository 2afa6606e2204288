"""The project's one base class for input errors, so the command line can print them as one line.

Every error that says "this input is not what was expected" (a config value, a results file, an
episode, an agent's checkpoint) derives from `SoftNavError`, usually beside the builtin it
already was (`ValueError`, ...), so callers that catch those keep working. `softnav` catches
`SoftNavError` and `OSError` at the top and prints `error: <message>`; `softnav --debug` shows
the traceback instead. Anything else escaping is a bug, and keeps its traceback.
"""

from __future__ import annotations


class SoftNavError(Exception):
    """An input (file, option, config value) is not what was expected; the message names it."""
