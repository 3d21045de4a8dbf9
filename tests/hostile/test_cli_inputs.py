"""`rtctl gains verify | install | synth` and `rtctl foxglove` given bad files and
arguments: one clear line on stderr, a non-zero exit, never a traceback, and the store left
as it was."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from rtctl.design import gains
from rtctl.errors import ExitStatus

from ..conftest import PAPER_GAINS, ROOT


def rtctl(*args: str, stdin: bytes | None = None) -> subprocess.CompletedProcess:
    r = subprocess.run([sys.executable, "-m", "rtctl.apps.cli", *args], capture_output=True,
                       cwd=ROOT, timeout=120, input=stdin)
    r.stdout, r.stderr = r.stdout.decode(errors="replace"), r.stderr.decode(errors="replace")
    assert "Traceback" not in r.stderr, r.stderr
    return r


def paper_text(old: str, new: str) -> str:
    return PAPER_GAINS.read_text().replace(old, new, 1)


@pytest.mark.parametrize("rate", ["0", "-1", "nan", "inf", "1kHz"])
def test_rate_that_is_not_a_positive_finite_number_of_Hz_is_refused(rate):
    r = rtctl("gains", "verify", str(PAPER_GAINS), f"--rate={rate}", "--no-margin")
    assert r.returncode == 2
    assert "argument --rate:" in r.stderr and "Hz" in r.stderr and repr(rate) in r.stderr


@pytest.mark.parametrize(("args", "words"), [
    (("gains", "verify", str(PAPER_GAINS), "--torque-limit=-3"), "argument --torque-limit:"),
    (("gains", "synth", "-o", "K.json", "--gamma0=0"), "argument --gamma0:"),
    (("gains", "synth", "-o", "K.json", "--weights=50,nan"), "argument --weights:"),
    (("gains", "synth", "-o", "K.json", "--weights=50"), "expected two finite numbers"),
    # The simulator's and daemon's clocks: a slowdown below 1 would run the rig faster than
    # life, a negative rate or run length none at all.
    (("run", "--embedded-sim", "--slowdown=0.5"), "argument --slowdown:"),
    (("run", "--embedded-sim", "--slowdown=nan"), "argument --slowdown:"),
    (("sim", "--lockstep", "--slowdown=-1"), "argument --slowdown:"),
    (("sim", "--lockstep", "--rate=-5"), "argument --rate:"),
    (("sim", "--lockstep", "--seconds=inf"), "argument --seconds:"),
    (("demo", "--seconds=-1"), "argument --seconds:"),
], ids=["torque-limit", "gamma0", "weights nan", "weights one", "run slowdown 0.5",
        "run slowdown nan", "sim slowdown -1", "sim rate -5", "sim seconds inf",
        "demo seconds -1"])
def test_other_numeric_arguments_are_refused_with_their_name(args, words):
    r = rtctl(*args)
    assert r.returncode == 2 and words in r.stderr


def hostile_files(tmp) -> dict[str, tuple[str, str]]:
    """name -> (path, words the message must hold)."""
    (tmp / "digits.json").write_text(paper_text("4.78", "9" * 400))
    (tmp / "huge.json").write_text(paper_text("4.78", "1e308"))
    (tmp / "deep.json").write_text('{"K": ' + "[" * 20_000 + "]" * 20_000 + "}")
    (tmp / "utf8.json").write_bytes(PAPER_GAINS.read_bytes().replace(b"K-star", b"K-\xc3star"))
    with (tmp / "big.json").open("wb") as f:
        f.truncate(100 << 20)
    (tmp / "zero.json").symlink_to("/dev/zero")
    (tmp / "dir.json").mkdir()
    return {
        "400 digits": (tmp / "digits.json", "K[0][0]: an integer of 400 digits"),
        "1e308": (tmp / "huge.json", "K[0][0]: 1e+308 is over the magnitude limit"),
        "deep": (tmp / "deep.json", "nested deeper than 16 levels"),
        "invalid UTF-8": (tmp / "utf8.json", "not UTF-8 text"),
        "100 MB": (tmp / "big.json", f"104857600 bytes, over the limit of {gains.MAX_FILE_BYTES}"),
        "/dev/zero": (tmp / "zero.json", "not a regular file: a character device"),
        "directory": (tmp / "dir.json", "not a regular file: a directory"),
        "missing": (tmp / "none.json", "cannot read: No such file or directory"),
    }


CASES = ["400 digits", "1e308", "deep", "invalid UTF-8", "100 MB", "/dev/zero", "directory",
         "missing"]


@pytest.mark.parametrize("case", CASES)
def test_gains_verify_of_a_hostile_file_is_one_clear_line(tmp_path, case):
    path, words = hostile_files(tmp_path)[case]
    r = rtctl("gains", "verify", str(path), "--no-margin")
    assert r.returncode == ExitStatus.BAD_INPUT, r.stderr
    assert r.stderr.startswith(f"rtctl: {path}: ") and words in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize("case", ["invalid UTF-8", "100 MB", "/dev/zero", "directory", "missing"])
def test_gains_install_of_an_unreadable_file_is_refused_before_any_daemon(tmp_path, case):
    """What the CLI reads it checks; what the text says, the daemon's parse checks."""
    path, words = hostile_files(tmp_path)[case]
    r = rtctl("gains", "install", str(path), "--socket", str(tmp_path / "no.sock"))
    assert r.returncode == ExitStatus.BAD_INPUT and words in r.stderr, r.stderr
    assert "no rtctl daemon" not in r.stderr  # the file is refused before the socket is tried


@pytest.mark.parametrize("case", ["400 digits", "deep", "directory", "missing"])
def test_offline_install_of_a_hostile_file_leaves_the_store_as_it_was(tmp_path, case):
    state = tmp_path / "state"
    assert rtctl("gains", "install", "--offline", str(PAPER_GAINS), "--state-dir",
                 str(state)).returncode == 0
    before = sorted(os.listdir(state / "gains"))
    path, words = hostile_files(tmp_path)[case]
    r = rtctl("gains", "install", "--offline", str(path), "--state-dir", str(state))
    assert r.returncode == ExitStatus.BAD_INPUT and words in r.stderr
    assert sorted(os.listdir(state / "gains")) == before


@pytest.mark.parametrize(("data", "words"), [
    (b'{"K": [[4.78, 11.38, 21.39, 4.44]], "x": "\xff"}', "<stdin>: file: not UTF-8 text"),
    (b" " * (gains.MAX_FILE_BYTES + 10),
     f"<stdin>: file: over the limit of {gains.MAX_FILE_BYTES} bytes"),
    (b"[" * 20_000, "<stdin>: json: nested deeper than 16 levels"),
], ids=["invalid UTF-8", "over the size limit", "deep"])
def test_gains_verify_from_stdin_is_bounded_and_checked(data, words):
    r = rtctl("gains", "verify", "-", "--no-margin", stdin=data)
    assert r.returncode == ExitStatus.BAD_INPUT and words in r.stderr


def test_degenerate_certificate_with_1e10_rounding_is_refused_by_verify(tmp_path):
    doc = json.loads(PAPER_GAINS.read_text())
    doc["certificate"]["P"] = [[1000, 0, 0, 0], [0, 1e-6, 0, 0], [0, 0, 1e-6, 0],
                               [0, 0, 0, 1e-6]]
    doc["certificate"]["rounding"] = {"K": 1e10, "P": 1e10, "tau_inv": 1e10, "eps": 1e10}
    doc["sha256"] = gains.canonical_hash(doc)
    path = tmp_path / "K.json"
    path.write_text(json.dumps(doc))
    r = rtctl("gains", "verify", str(path), "--no-margin")
    assert r.returncode == ExitStatus.BAD_INPUT and "VERIFIED" not in r.stdout
    assert "certificate.rounding.K: half-unit 1e+10 claims rounding" in r.stderr


def test_synth_into_a_missing_directory_is_one_clear_line(tmp_path):
    pytest.importorskip("rtctl.design.synth")
    r = rtctl("gains", "synth", "-o", str(tmp_path / "none" / "K.json"))
    assert r.returncode == ExitStatus.BAD_INPUT, r.stderr
    assert "cannot write: No such file or directory" in r.stderr


def test_a_driver_error_is_one_line_too():
    """drivers' errors are not RtctlErrors (drivers depends on nothing in rtctl); the CLI
    still reports a bus that cannot be opened as one line, with the rig's exit status."""
    r = rtctl("sim", "--interface", "socketcan", "--channel", "rtctl-nosuch0", "--seconds", "1")
    assert r.returncode == ExitStatus.RIG, r.stderr
    assert r.stderr.splitlines()[-1].startswith("rtctl: cannot open CAN socketcan rtctl-nosuch0")


@pytest.mark.parametrize(("args", "words"), [
    (("--rig", "*"), "argument --rig: a rig's name is 1 to 64 letters"),
    (("--rig", "a/b"), "argument --rig:"),
    (("--rig", "**"), "argument --rig:"),
    (("--rig", ""), "argument --rig:"),
    (("--rig", "x" * 65), "argument --rig:"),
    (("--port", "70000"), "argument --port: a TCP port is 0..65535"),
    (("--port", "-1"), "argument --port:"),
    (("--port", "http"), "argument --port: expected a TCP port number"),
    (("--user", "x"), "--user and --password-file go together"),
], ids=["wildcard", "two chunks", "double wildcard", "empty", "too long", "port high",
        "port negative", "port word", "user alone"])
def test_rtctl_foxglove_refuses_what_would_follow_the_wrong_keys_or_serve_nowhere(args,
                                                                                    words):
    """A wildcard rig would merge every rig's state into one scene: refused at the start."""
    r = rtctl("foxglove", "--seconds", "1", "--port", "0", *args)
    assert r.returncode == ExitStatus.USAGE, r.stdout + r.stderr
    assert words in r.stderr and "serving" not in r.stdout
