"""Log lines as journald wants them: a priority on each, and no doubled timestamp.

Under systemd, stderr is the journal's stream: $JOURNAL_STREAM names its device and inode
(systemd.exec(5)). Each line then starts with sd-daemon(3)'s "<N>" syslog priority, so that
`journalctl -p warning` filters, and carries no time (journald stamps each line) and no
program name (the unit's SyslogIdentifier= is the tag). Anywhere else a line carries a time
and the program's name. Written here, not taken from systemd-python: its JournalHandler
needs libsystemd's headers to build, and the prefix is the whole protocol.
"""

from __future__ import annotations

import logging
import os
import sys

# logging's levels → syslog priorities (sd-daemon(3): SD_CRIT 2 ... SD_DEBUG 7).
PRIORITIES = ((logging.CRITICAL, 2), (logging.ERROR, 3), (logging.WARNING, 4),
              (logging.INFO, 6))
DEBUG_PRIORITY = 7


def priority(levelno: int) -> int:
    return next((p for level, p in PRIORITIES if levelno >= level), DEBUG_PRIORITY)


class JournalFormatter(logging.Formatter):
    """"<N>" + `tag` + the message: for a stream journald reads."""

    def __init__(self, tag: str = "") -> None:
        super().__init__("%(message)s")
        self.tag = tag

    def format(self, record: logging.LogRecord) -> str:
        return f"<{priority(record.levelno)}>{self.tag}{super().format(record)}"


def stderr_is_the_journal() -> bool:
    """Whether fd 2 is the stream $JOURNAL_STREAM names ("device:inode")."""
    stream = os.environ.get("JOURNAL_STREAM", "")
    try:
        st = os.fstat(2)
    except OSError:
        return False
    return stream == f"{st.st_dev}:{st.st_ino}"


def setup_logging(program: str, level: int | str = logging.INFO,
                  journal_tag: str = "") -> None:
    """The process's log lines on stderr. `journal_tag` starts each journal line: for a
    child that shares its parent's stream (the telemetry process), so its lines are told
    apart under the parent's identifier."""
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(JournalFormatter(journal_tag) if stderr_is_the_journal()
                         else logging.Formatter(f"%(asctime)s {program} %(message)s"))
    logging.basicConfig(level=level, handlers=[handler], force=True)
