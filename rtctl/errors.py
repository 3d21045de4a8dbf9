"""The one exception family of rtctl: every error a user can cause or fix derives from it.

The CLI prints these as one line and exits non-zero; anything else is a bug and keeps
its traceback.
"""


class RtctlError(Exception):
    """An error with a message that names what is wrong and where."""
