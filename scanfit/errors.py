"""The one exception type every user-facing failure raises.

Stages catch :class:`ScanfitError` at the command line and print its message on one line, so
each message must say which file (or argument) is wrong and what is wrong with it.
"""


class ScanfitError(Exception):
    """A problem with the user's input, environment or artifacts (not a bug in scanfit)."""
