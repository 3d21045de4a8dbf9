"""The control commands by name, in one place: the socket's, the daemon's, the loop's."""

from __future__ import annotations

from enum import StrEnum


class CommandName(StrEnum):
    STATUS = "status"
    ARM = "arm"
    STOP = "stop"
    RESET = "reset"
    GAINS_INSTALL = "gains_install"
    GAINS_LIST = "gains_list"
    GAINS_ROLLBACK = "gains_rollback"
    EXCITE = "excite"  # `rtctl identify --excite`: a cart reference and PRBS while balancing
    SWAP_GAINS = "swap_gains"  # the daemon's to the loop, after a verified install
    START_EXCITATION = "start_excitation"  # the daemon's to the loop, once it is bounded


# What a client may send on the control socket.
SOCKET_COMMANDS = tuple(c for c in CommandName
                        if c not in (CommandName.SWAP_GAINS, CommandName.START_EXCITATION))
# Carried out by the loop at a cycle boundary; the others by the daemon.
LOOP_COMMANDS = frozenset({CommandName.STATUS, CommandName.ARM, CommandName.STOP,
                           CommandName.RESET})
# Those that change the supervisor's mode (Request of the same name).
MODE_COMMANDS = frozenset({CommandName.ARM, CommandName.STOP, CommandName.RESET})
