"""The one exception family of rtctl: every error a user can cause or fix derives from it.

The CLI prints these as one line and exits non-zero; anything else is a bug and keeps
its traceback. The drivers have their own family (`drivers.errors.DriverError`: drivers
depends on nothing in rtctl); `USER_ERRORS` is both, for every place that reports one.
"""

from drivers.errors import DriverError


class RtctlError(Exception):
    """An error with a message that names what is wrong and where."""


USER_ERRORS = (RtctlError, DriverError)
