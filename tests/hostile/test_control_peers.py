"""Who may use the control socket is the kernel's word (SO_PEERCRED), not the socket file's
mode: a client of another user, outside the socket's group, is refused with an error that
names it and nothing is carried out, even with the file opened to everyone; a member is
admitted, and each command that acts is logged with its uid and pid. The clients run as
`nobody` (uid 65534) in a process of their own, as an intruder would."""

from __future__ import annotations

import json
import logging
import os
import shutil
import stat
import subprocess
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest

from rtctl.runtime import control
from rtctl.runtime.control import MAX_CONNECTIONS, ControlServer

NOBODY = 65534
SYSTEM_PYTHON = "/usr/bin/python3"  # the test's own interpreter may sit in root's home (0700)
ANSWER_TIMEOUT_S = 10.0

# One request, its answer printed; or, with a count, that many connections held open.
CLIENT = """
import socket, sys
path, request, held = sys.argv[1], sys.argv[2].encode(), int(sys.argv[3])
if held:
    keep = []
    for _ in range(held):
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        s.connect(path)
        keep.append(s)
    print("held", flush=True)
    sys.stdin.readline()
    sys.exit(0)
s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
s.settimeout(10)
s.connect(path)
s.sendall(request + b"\\n")
out = b""
while chunk := s.recv(65536):
    out += chunk
print(out.decode(), end="")
"""

pytestmark = pytest.mark.skipif(os.geteuid() != 0 or not Path(SYSTEM_PYTHON).exists(),
                                reason="needs root (to run a client as nobody) and "
                                       f"{SYSTEM_PYTHON}")


@pytest.fixture
def served() -> Iterator[tuple[ControlServer, list[dict]]]:
    """A server in a directory `nobody` can reach, whose handler records what it carried out."""
    where = Path(tempfile.mkdtemp(prefix="rtctl-peers-", dir="/tmp"))
    where.chmod(0o755)
    carried_out: list[dict] = []

    def handler(request: dict) -> dict:
        carried_out.append(request)
        return {"ok": True, "message": f"{request['cmd']} done"}

    server = ControlServer(where / "control.sock", handler).start()
    try:
        yield server, carried_out
    finally:
        server.stop()
        shutil.rmtree(where)


def as_nobody(path: Path, request: dict, group: int = NOBODY, held: int = 0
              ) -> subprocess.Popen[str]:
    return subprocess.Popen([SYSTEM_PYTHON, "-c", CLIENT, str(path), json.dumps(request),
                             str(held)], user=NOBODY, group=group, extra_groups=[],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def answer_of(client: subprocess.Popen[str]) -> dict:
    out, err = client.communicate(timeout=ANSWER_TIMEOUT_S)
    assert client.returncode == 0, err
    return json.loads(out)


def test_a_peer_outside_the_group_is_refused_even_with_the_socket_opened_to_everyone(
        served, caplog):
    server, carried_out = served
    os.chmod(server.path, 0o666)  # as a careless chmod would leave it
    gid = server.path.stat().st_gid
    with caplog.at_level(logging.INFO, logger="rtctl"):
        reply = answer_of(as_nobody(server.path, {"cmd": "arm"}))
    assert reply["ok"] is False, reply
    assert reply["error"].startswith(f"refused: uid {NOBODY} (pid ") and (
        f"(gid {gid}); nothing carried out" in reply["error"]), reply
    assert carried_out == []
    assert any("event=control_refused refused=1 uid=65534" in r.getMessage()
               for r in caplog.records), caplog.text
    # The owner is still served, and the refusal changed nothing for it.
    assert control.call(server.path, {"cmd": "status"}, timeout=ANSWER_TIMEOUT_S)["ok"]
    assert [r["cmd"] for r in carried_out] == ["status"]


def test_a_member_of_the_group_is_admitted_and_its_arm_is_logged_with_its_uid_and_pid(
        served, caplog):
    server, carried_out = served
    gid = server.path.stat().st_gid
    assert stat.S_IMODE(server.path.stat().st_mode) == 0o660
    with caplog.at_level(logging.INFO, logger="rtctl"):
        client = as_nobody(server.path, {"cmd": "arm"}, group=gid)
        reply = answer_of(client)
        assert control.call(server.path, {"cmd": "status"}, timeout=ANSWER_TIMEOUT_S)["ok"]
    assert reply == {"ok": True, "message": "arm done"}
    assert [r["cmd"] for r in carried_out] == ["arm", "status"]
    audit = [r.getMessage() for r in caplog.records if "event=control_command" in
             r.getMessage()]
    # status reads; it is not logged as an act.
    assert audit == [f"event=control_command cmd=arm uid={NOBODY} pid={client.pid}"], audit


def test_a_flood_of_refused_connections_is_bounded_and_the_owner_still_served(served):
    server, carried_out = served
    os.chmod(server.path, 0o666)
    flood = as_nobody(server.path, {}, held=3 * MAX_CONNECTIONS)
    try:
        assert flood.stdout is not None and flood.stdout.readline() == "held\n", (
            flood.stderr.read() if flood.stderr else "")
        reply = control.call(server.path, {"cmd": "stop"}, timeout=ANSWER_TIMEOUT_S)
        held = [c for c in list(server._conns.values()) if c.refused]
    finally:
        flood.kill()
        flood.wait(timeout=ANSWER_TIMEOUT_S)
    assert reply == {"ok": True, "message": "stop done"}
    assert carried_out == [{**carried_out[0], "cmd": "stop"}]
    assert 0 < len(held) <= MAX_CONNECTIONS, len(held)
