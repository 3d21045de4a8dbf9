"""`rtctl identify` given files that are not usable recordings: a line that names the file
and what is wrong, a non-zero exit, never a traceback, nothing written."""

from __future__ import annotations

import contextlib
import io
import json
import subprocess
import sys
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.writer import Writer

from rtctl.apps.cli import main
from rtctl.errors import ExitStatus

from ..conftest import ROOT


def rtctl(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    r = subprocess.run([sys.executable, "-m", "rtctl.apps.cli", "identify", *args, "--config",
                        str(ROOT / "configs/sim-identify.toml")], capture_output=True, text=True,
                       cwd=cwd, timeout=120, stdin=subprocess.DEVNULL)
    assert "Traceback" not in r.stderr, r.stderr
    return r


def mcap_with(path: Path, topic: str, messages: list[dict]) -> Path:
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        schema = w.register_schema("x", "jsonschema", b"{}")
        channel = w.register_channel(topic, "json", schema)
        for i, m in enumerate(messages):
            w.add_message(channel, log_time=i, publish_time=i, data=json.dumps(m).encode())
        w.finish()
    return path


def refused(r: subprocess.CompletedProcess, status: int, *words: str) -> None:
    assert r.returncode == status, (r.returncode, r.stdout, r.stderr)
    text = r.stdout + r.stderr
    for w in words:
        assert w in text, text


def test_a_missing_file_and_a_directory_are_refused(tmp_path):
    refused(rtctl(str(tmp_path / "nope.mcap"), cwd=tmp_path), ExitStatus.BAD_INPUT,
            "nope.mcap: cannot read: No such file or directory")
    refused(rtctl(str(tmp_path), cwd=tmp_path), ExitStatus.BAD_INPUT,
            "not a regular file: a directory")
    assert not (tmp_path / "identified.toml").exists()


def test_a_file_that_is_not_mcap_is_refused(tmp_path):
    bad = tmp_path / "run.mcap"
    bad.write_text("t_s,x_c_m\n0,0\n")
    refused(rtctl(str(bad), cwd=tmp_path), ExitStatus.BAD_INPUT, "run.mcap: not an MCAP file")


def test_an_mcap_that_is_not_an_rtctl_recording_is_refused(tmp_path):
    other = mcap_with(tmp_path / "other.mcap", "/imu", [{"a": 1}] * 10)
    refused(rtctl(str(other), cwd=tmp_path), ExitStatus.BAD_INPUT,
            "other.mcap: no /state and /command messages")


def test_a_recording_from_before_the_measured_positions_is_refused(tmp_path):
    old = tmp_path / "old.mcap"
    with open(old, "wb") as f:
        w = Writer(f)
        w.start()
        schema = w.register_schema("x", "jsonschema", b"{}")
        state = w.register_channel("/state", "json", schema)
        command = w.register_channel("/command", "json", schema)
        for i in range(10):
            w.add_message(state, log_time=i, publish_time=i, data=json.dumps(
                {"seq": i, "x_c_m": 0.0, "theta_rad": 0.0, "mode": "RUNNING"}).encode())
            w.add_message(command, log_time=i, publish_time=i, data=json.dumps(
                {"seq": i, "torque_cmd_Nm": 0.0, "torque_actual_Nm": 0.0}).encode())
        w.finish()
    refused(rtctl(str(old), cwd=tmp_path), ExitStatus.BAD_INPUT,
            "old.mcap: /state message 1: no field x_c_measured_m (recorded by another version "
            "of rtctl, or not by rtctl)")


def test_no_recording_at_all_says_what_to_give(tmp_path):
    refused(rtctl(cwd=tmp_path), ExitStatus.BAD_INPUT, "give the recordings to identify from")


def rtctl_here(*args: str, cwd: Path) -> tuple[int, str]:
    """`rtctl identify` in this process (its main(), as the console script calls it): the
    exit status and what it printed. A fuzzer's examples, without an interpreter each."""
    out = io.StringIO()
    with contextlib.chdir(cwd), contextlib.redirect_stdout(out), \
            contextlib.redirect_stderr(out):
        status = main(["identify", *args, "--config", str(ROOT / "configs/sim-identify.toml")])
    said = out.getvalue()
    assert status != ExitStatus.BUG and "Traceback" not in said, said
    return status, said


@settings(max_examples=25, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(tail=st.binary(min_size=0, max_size=400))
def test_mcap_magic_then_anything_is_a_clear_refusal(tmp_path, tail):
    bad = tmp_path / "fuzz.mcap"
    bad.write_bytes(b"\x89MCAP0\r\n" + tail)
    status, said = rtctl_here(str(bad), cwd=tmp_path)
    assert status in (ExitStatus.BAD_INPUT, ExitStatus.FAILED), said
    assert "fuzz.mcap" in said
    assert not (tmp_path / "identified.toml").exists()


@pytest.mark.parametrize("args, words", [
    (("--round-trip", "--seconds", "-3"), "--seconds"),
    (("--excite", "--amplitude-Nm", "big"), "--amplitude-Nm"),
    (("--excite", "--bit-s", "0"), "--bit-s"),
])
def test_bad_numbers_on_the_command_line_are_usage_errors(tmp_path, args, words):
    r = rtctl(*args, cwd=tmp_path)
    assert r.returncode in (ExitStatus.USAGE, ExitStatus.BAD_INPUT), (r.stdout, r.stderr)
    assert words in r.stderr and "unrecognized" not in r.stderr, r.stderr
