"""Zenoh logins: the router's credentials file (Zenoh's usrpwd dictionary, `user:password`
a line, the password everything after the first colon) and a watcher's password file.
A user name is a rig name, since it is what that user may publish under (`rtctl/<user>`)."""

from __future__ import annotations

import re
from pathlib import Path

from rtctl.errors import RtctlError
from rtctl.files import read_bounded

MAX_CREDENTIALS_BYTES = 1 << 20
MAX_PASSWORD_BYTES = 4096
USER_NAME = r"[A-Za-z0-9_-]{1,64}"  # as [rig] name: one key chunk


class CredentialsError(RtctlError):
    """A credentials or password file that cannot be used; the message names it."""


def _text(path: Path, limit: int, what: str, option: str) -> str:
    def error(text: str) -> CredentialsError:
        return CredentialsError(f"{option} {path}: {text}")

    try:
        return read_bounded(path, limit, what, error).decode("utf-8")
    except UnicodeDecodeError as exc:
        raise error(f"not UTF-8 text (byte {exc.start})") from None


def read_users(path: Path) -> list[str]:
    """The user names of a credentials file, checked line by line."""
    users: list[str] = []
    for n, line in enumerate(_text(path, MAX_CREDENTIALS_BYTES, "a credentials file",
                                   "--credentials").splitlines(), 1):
        if not line.strip():
            continue  # Zenoh skips blank lines too
        user, colon, password = line.partition(":")
        where = f"--credentials {path} line {n}"
        if not colon or not password:
            raise CredentialsError(f"{where}: expected user:password")
        if not re.fullmatch(USER_NAME, user):
            raise CredentialsError(f"{where}: user {user[:80]!r} must be 1 to 64 letters, "
                                   "digits, '-' or '_': a rig's user is its [rig] name")
        if user in users:
            raise CredentialsError(f"{where}: user {user!r} given twice")
        users.append(user)
    if not users:
        raise CredentialsError(f"--credentials {path}: no user:password line")
    return users


def pem(path: Path, option: str) -> str:
    """A PEM file's absolute path, once it reads as one (Zenoh reads it itself)."""
    if b"-----BEGIN " not in _text(path, MAX_CREDENTIALS_BYTES, "a PEM file", option).encode():
        raise CredentialsError(f"{option} {path}: not PEM (no -----BEGIN line)")
    return str(path.resolve())


def read_password(path: Path) -> str:
    """A password file's first line (its newline not part of it)."""
    lines = _text(path, MAX_PASSWORD_BYTES, "a password file", "--password-file").splitlines()
    if not lines or not lines[0]:
        raise CredentialsError(f"--password-file {path}: empty; the password is its first "
                               "line")
    return lines[0]
