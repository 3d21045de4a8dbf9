"""The one exception family of drivers: a bus or a device that cannot be used.

drivers depends on nothing in rtctl, so this is not an RtctlError; rtctl catches both
(`rtctl.errors.USER_ERRORS`) wherever it reports an error as one line.
"""


class DriverError(Exception):
    """A bus or device error with a message that names the interface, node and object."""
