"""Log lines for journald: a "<N>" priority when stderr is the journal's stream, a time
and the program's name anywhere else (the systemd VM test has journald itself filter)."""

from __future__ import annotations

import os
import subprocess
import sys

SCRIPT = ("import logging; from rtctl.journal import setup_logging; "
          "setup_logging('rtctl-x', journal_tag='{tag}'); log = logging.getLogger('rtctl'); "
          "log.info('event=info ready'); log.warning('event=mode mode=FAULT'); "
          "log.error('broken'); log.critical('event=watchdog action=silent')")


def run(tmp_path, journal: bool, tag: str = "") -> list[str]:
    err = tmp_path / "stderr"
    with err.open("w") as f:
        st = os.fstat(f.fileno())
        env = {**os.environ, "JOURNAL_STREAM": f"{st.st_dev}:{st.st_ino}" if journal
               else "0:0"}
        subprocess.run([sys.executable, "-c", SCRIPT.format(tag=tag)], stderr=f, env=env,
                       check=True, timeout=60)
    return err.read_text().splitlines()


def test_on_the_journals_stream_each_line_has_its_priority_and_no_time(tmp_path):
    assert run(tmp_path, journal=True) == [
        "<6>event=info ready", "<4>event=mode mode=FAULT", "<3>broken",
        "<2>event=watchdog action=silent"]


def test_a_child_on_its_parents_stream_tags_its_lines(tmp_path):
    assert run(tmp_path, journal=True, tag="telemetry: ")[1] == \
        "<4>telemetry: event=mode mode=FAULT"


def test_elsewhere_a_line_has_a_time_and_the_programs_name(tmp_path):
    lines = run(tmp_path, journal=False)
    assert len(lines) == 4 and all(" rtctl-x " in line for line in lines)
    assert not any(line.startswith("<") for line in lines)
