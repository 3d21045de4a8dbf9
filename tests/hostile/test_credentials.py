"""`rtctl router --credentials` and `rtctl watch --password-file` with files that cannot be
used: exit 3, the file and line named, nothing started, never a traceback."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rtctl.apps.cli import main
from rtctl.errors import ExitStatus
from rtctl.telemetry.credentials import CredentialsError, read_users

from ..zenoh_peer import free_port

CASES = [
    ("no colon", b"rig-a\n", "line 1: expected user:password"),
    ("no password", b"rig-a:pa\nrig-b:\n", "line 2: expected user:password"),
    ("a user that is no rig name", b"rig a:pa\n", "line 1: user 'rig a' must be 1 to 64"),
    ("a user with a slash", b"rig/b:pa\n", "user 'rig/b' must be"),
    ("twice", b"rig-a:pa\n\nrig-a:pb\n", "line 3: user 'rig-a' given twice"),
    ("empty", b"", "no user:password line"),
    ("blank lines only", b"\n \n", "no user:password line"),
    ("not UTF-8", b"rig-a:\xff\xfe\n", "not UTF-8 text (byte 6)"),
]


@pytest.mark.parametrize("content, says", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_a_credentials_file_that_cannot_be_used_is_named_and_no_router_starts(
        tmp_path, capsys, content, says):
    path = tmp_path / "credentials"
    path.write_bytes(content)
    status = main(["router", "--listen", f"tcp/127.0.0.1:{free_port()}", "--credentials",
                   str(path)])
    err = capsys.readouterr()
    assert status == ExitStatus.BAD_INPUT, err
    assert f"--credentials {path}" in err.err and says in err.err, err.err
    assert "listening" not in err.out


@pytest.mark.parametrize("what", ["missing", "directory", "fifo", "/dev/zero"])
def test_a_credentials_path_that_is_no_file_is_named_for_what_it_is(tmp_path, capsys, what):
    path = {"missing": tmp_path / "none", "directory": tmp_path, "fifo": tmp_path / "fifo",
            "/dev/zero": Path("/dev/zero")}[what]
    if what == "fifo":
        os.mkfifo(path)
    status = main(["router", "--listen", f"tcp/127.0.0.1:{free_port()}", "--credentials",
                   str(path)])
    err = capsys.readouterr().err
    assert status == ExitStatus.BAD_INPUT, err
    assert f"--credentials {path}: " in err and ("cannot read" in err or "not a regular" in err)


@pytest.mark.parametrize("content, says", [(b"", "empty"), (b"\npw\n", "empty"),
                                           (b"\xff\n", "not UTF-8")])
def test_a_watchers_password_file_that_cannot_be_used_is_named(tmp_path, capsys, content, says):
    path = tmp_path / "password"
    path.write_bytes(content)
    status = main(["watch", "--connect", f"tcp/127.0.0.1:{free_port()}", "--seconds", "1",
                   "--user", "watch", "--password-file", str(path)])
    err = capsys.readouterr().err
    assert status == ExitStatus.BAD_INPUT, err
    assert f"--password-file {path}: {says}" in err, err


def test_a_user_without_a_password_file_is_a_usage_error(capsys):
    status = main(["watch", "--connect", f"tcp/127.0.0.1:{free_port()}", "--seconds", "1",
                   "--user", "watch"])
    assert status == ExitStatus.USAGE
    assert "--user and --password-file go together" in capsys.readouterr().err


@settings(max_examples=60, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(content=st.binary(max_size=300))
def test_any_credentials_file_is_users_or_a_named_refusal(tmp_path, content):
    path = tmp_path / "credentials"
    path.write_bytes(content)
    try:
        users = read_users(path)
    except CredentialsError as exc:
        assert str(exc).startswith(f"--credentials {path}"), exc
        return
    assert users and len(set(users)) == len(users)
    lines = content.decode().splitlines()
    assert users == [ln.partition(":")[0] for ln in lines if ln.strip()]


@pytest.mark.parametrize("content, says", [(b"", "not PEM"), (b"\x00\xff", "not UTF-8"),
                                           (b"certificate\n", "not PEM")])
def test_a_tls_file_that_is_no_pem_is_named_and_no_router_starts(tmp_path, capsys, content,
                                                                  says):
    bad, good = tmp_path / "bad.pem", tmp_path / "key.pem"
    bad.write_bytes(content)
    good.write_text("-----BEGIN PRIVATE KEY-----\n")
    status = main(["router", "--listen", f"tls/127.0.0.1:{free_port()}", "--tls-certificate",
                   str(bad), "--tls-key", str(good)])
    out = capsys.readouterr()
    assert status == ExitStatus.BAD_INPUT, out
    assert f"--tls-certificate {bad}: {says}" in out.err and "listening" not in out.out


def test_a_certificate_without_its_key_is_a_usage_error(tmp_path, capsys):
    status = main(["router", "--tls-certificate", str(tmp_path / "cert.pem")])
    assert status == ExitStatus.USAGE
    assert "--tls-certificate and --tls-key go together" in capsys.readouterr().err
