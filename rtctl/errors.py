"""The one exception family of rtctl, and the exit status each error gives.

Every error a user can cause or fix derives from `RtctlError` (or, from the drivers,
`DriverError`: the drivers depend on nothing in rtctl): the CLI prints it as one line and
exits with its status. Anything else is a bug and keeps its traceback (status 70).
"""

from enum import IntEnum, unique

from rtctl_drivers.errors import DriverError


@unique
class ExitStatus(IntEnum):
    """What `rtctl` exits with; `rtctl --help` and the README list them."""

    OK = 0
    FAILED = 1  # it ran, and the answer is no: a check failed, a request refused, no balance
    USAGE = 2  # the command line (argparse's own status)
    BAD_INPUT = 3  # a file, config or value that cannot be used; the message names it
    NO_DAEMON = 4  # the daemon's control socket: nobody there, or no answer in time
    RIG = 5  # the CAN bus or a device: cannot be opened, does not answer, refuses
    UNAVAILABLE = 6  # this host lacks something: an extra not installed, a port taken
    BUG = 70  # an uncaught exception: a bug in rtctl (sysexits' EX_SOFTWARE)


class RtctlError(Exception):
    """An error with a message that names what is wrong and where."""

    exit_status = ExitStatus.BAD_INPUT


class UnavailableError(RtctlError):
    """Something this host lacks (an optional extra, a free port); the message says how to
    get it."""

    exit_status = ExitStatus.UNAVAILABLE


USER_ERRORS = (RtctlError, DriverError)


def exit_status_of(exc: RtctlError | DriverError) -> ExitStatus:
    return ExitStatus.RIG if isinstance(exc, DriverError) else exc.exit_status


def describe_exit_statuses() -> str:
    """The table for `rtctl --help`."""
    words = {ExitStatus.OK: "done; the check passed, the run balanced",
             ExitStatus.FAILED: "it ran and the answer is no (a check failed, the daemon "
                                "refused, no balance, no rig seen)",
             ExitStatus.USAGE: "the command line is wrong",
             ExitStatus.BAD_INPUT: "a file, config or value cannot be used (named)",
             ExitStatus.NO_DAEMON: "no daemon at the control socket, or no answer in time",
             ExitStatus.RIG: "the CAN bus or a device cannot be opened or does not answer",
             ExitStatus.UNAVAILABLE: "this host lacks something (an extra, a free port)",
             ExitStatus.BUG: "a bug in rtctl (the traceback is printed)"}
    return "exit status:\n" + "\n".join(f"  {int(s):>2}  {words[s]}" for s in ExitStatus)
