"""The control socket under attack: nothing a client sends or withholds kills the server,
starves the other clients, or has a command carried out after its sender gave up."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from rtctl.errors import ExitStatus, UnavailableError
from rtctl.runtime import control
from rtctl.runtime.commands import SOCKET_COMMANDS
from rtctl.runtime.control import (
    MAX_CONNECTIONS,
    MAX_IN_FLIGHT,
    ControlServer,
)
from rtctl.runtime.notify import Notifier
from rtctl.vocabulary import Mode

from ..conftest import PAPER_GAINS, ROOT
from .conftest import make_rig

pytestmark = pytest.mark.realtime  # on the host's clock

ANSWER_TIMEOUT_S = 10.0  # bounded waits: a test that hits one fails and says so


def exchange(path: Path, data: bytes, timeout_s: float = ANSWER_TIMEOUT_S) -> bytes:
    """Send raw bytes, read everything until the server closes: its whole answer."""
    with control.connect(path, timeout_s) as s:
        s.sendall(data)
        out = b""
        try:
            while chunk := s.recv(65536):
                out += chunk
        except TimeoutError:
            pytest.fail(f"no complete answer within {timeout_s:g} s to {data[:80]!r}; "
                        f"got {out[:200]!r}")
    return out


def refusal(answer: bytes) -> str:
    """The one JSON line of a refused request; its error text."""
    assert answer.endswith(b"\n") and answer.count(b"\n") == 1, answer[:300]
    reply = json.loads(answer)
    assert reply["ok"] is False and isinstance(reply["error"], str) and reply["error"], reply
    return reply["error"]


def status_ok(path: Path, timeout_s: float = ANSWER_TIMEOUT_S) -> dict:
    reply = control.call(path, {"cmd": "status"}, timeout=timeout_s)
    assert reply["ok"], reply
    return reply


def connected(path: Path) -> socket.socket:
    return control.connect(path, ANSWER_TIMEOUT_S)


# -- reproductions ---------------------------------------------------------------------------
def test_request_of_200000_brackets_is_answered_and_server_lives(live_rig):
    path = live_rig.daemon.socket_path
    error = refusal(exchange(path, b"[" * 200_000 + b"\n"))
    assert "nested 200000 deep" in error and f"at most {control.MAX_DEPTH}" in error, error
    assert live_rig.daemon.server.alive(max_age_s=2.0)
    status_ok(path)
    assert control.call(path, {"cmd": "stop"}, timeout=ANSWER_TIMEOUT_S)["ok"]


def test_request_over_the_size_limit_is_refused_before_it_is_parsed(live_rig):
    path = live_rig.daemon.socket_path
    error = refusal(exchange(path, b" " * (control.MAX_REQUEST_BYTES + 1) + b"\n"))
    assert f"request larger than {control.MAX_REQUEST_BYTES} bytes" in error, error
    status_ok(path)
    assert control.call(path, {"cmd": "stop"}, timeout=ANSWER_TIMEOUT_S)["ok"]


def test_request_of_30000_brackets_within_the_size_limit_is_refused_for_its_depth(live_rig):
    path = live_rig.daemon.socket_path
    error = refusal(exchange(path, b"[" * 30_000 + b"]" * 30_000 + b"\n"))
    assert "nested 30000 deep" in error and f"at most {control.MAX_DEPTH}" in error, error
    error = refusal(exchange(path, b'{"cmd": [[[' + b"{" * 40_000 + b"\n"))
    assert "nested 40004 deep" in error, error
    assert live_rig.daemon.server.alive(max_age_s=2.0)
    status_ok(path)


def test_a_client_sending_a_byte_every_8_s_does_not_hold_up_status_or_stop(live_rig):
    path = live_rig.daemon.socket_path
    with connected(path) as slow:
        slow.sendall(b"{")  # and then nothing for a while: the next byte would be 8 s away
        t0 = time.monotonic()
        status_ok(path, timeout_s=2.0)
        assert control.call(path, {"cmd": "stop"}, timeout=2.0)["ok"]
        took_s = time.monotonic() - t0
    assert took_s < 2.0, f"status and stop took {took_s:.3f} s beside a slow client"


def test_200_held_open_connections_leave_stop_answered(live_rig):
    path = live_rig.daemon.socket_path
    held = [connected(path) for _ in range(200)]
    try:
        for s in held[::7]:
            s.sendall(b'{"cmd": ')  # some begun, none finished
        t0 = time.monotonic()
        reply = control.call(path, {"cmd": "stop"}, timeout=2.0)
        took_s = time.monotonic() - t0
    finally:
        for s in held:
            s.close()
    assert reply["ok"], reply
    assert took_s < 1.0, f"stop took {took_s:.3f} s beside 200 held-open connections"
    status_ok(path)


def test_the_oldest_incomplete_connection_is_evicted_for_a_newcomer(live_rig):
    path = live_rig.daemon.socket_path
    held = [connected(path) for _ in range(MAX_CONNECTIONS)]
    try:
        time.sleep(0.2)  # all accepted, in this order, before the newcomer
        held[0].settimeout(ANSWER_TIMEOUT_S)
        status_ok(path)  # the newcomer: heard
        error = refusal(held[0].recv(65536))
        assert "evicted" in error, error
    finally:
        for s in held:
            s.close()


def test_an_incomplete_request_is_answered_at_its_read_deadline(live_rig, monkeypatch):
    monkeypatch.setattr(control, "READ_DEADLINE_S", 0.5)
    with connected(live_rig.daemon.socket_path) as s:
        s.settimeout(ANSWER_TIMEOUT_S)
        s.sendall(b'{"cmd": "sta')
        t0 = time.monotonic()
        error = refusal(s.recv(65536))
        took_s = time.monotonic() - t0
    assert error == "request incomplete after 0.5 s"
    assert took_s < 0.5 + 2.0, f"answered {took_s:.3f} s after, for a 0.5 s deadline"


def test_request_past_its_deadline_is_refused_and_not_carried_out(live_rig):
    path = live_rig.daemon.socket_path
    before = status_ok(path)["mode"]
    late = json.dumps({"cmd": "arm", "deadline_s": time.monotonic() - 1.0}).encode() + b"\n"
    error = refusal(exchange(path, late))
    assert "arm: its deadline passed" in error and "not carried out" in error, error
    assert status_ok(path)["mode"] == before


@pytest.mark.parametrize("deadline", ["soon", True, [1], 1e300, float("nan")])
def test_a_deadline_that_is_no_monotonic_time_is_refused(live_rig, deadline):
    request = {"cmd": "arm", "deadline_s": deadline}
    error = refusal(exchange(live_rig.daemon.socket_path, json.dumps(request).encode() + b"\n"))
    assert "deadline_s" in error, error


@pytest.mark.parametrize("flag", ["yes", 1, None, [True]])
def test_a_percentiles_flag_that_is_no_boolean_is_refused(live_rig, flag):
    request = {"cmd": "status", "percentiles": flag}
    error = refusal(exchange(live_rig.daemon.socket_path, json.dumps(request).encode() + b"\n"))
    assert "\"percentiles\" must be true or false" in error, error


def test_status_gives_the_timing_percentiles_only_when_asked(live_rig):
    path = live_rig.daemon.socket_path
    plain = status_ok(path)["loop"]
    assert plain["cycles"] > 0 and "wake_error_us" not in plain
    asked = control.call(path, {"cmd": "status", "percentiles": True})["loop"]
    assert "p99" in asked["wake_error_us"] and asked["cycles"] >= plain["cycles"]


def run_held(rig) -> tuple[threading.Event, threading.Event]:
    """Lockstep: the loop runs, and stops at its first cycle's end (in its watchdog
    callback, `held` set) until `release` is set."""
    held, release = threading.Event(), threading.Event()

    def hold(_loop) -> None:
        if not release.is_set():
            held.set()
            release.wait(ANSWER_TIMEOUT_S)

    rig.loop.watchdog, rig.loop.watchdog_every = hold, 1
    rig.run_async()
    return held, release


def test_arm_whose_sender_gave_up_while_the_loop_was_held_is_never_carried_out(held_rig):
    """Lockstep: the loop is held at a cycle's end (in its watchdog callback) while the CLI
    waits for `arm`, the CLI's deadline passes, then the loop runs on."""
    rig = held_rig
    held, release = run_held(rig)
    try:
        assert held.wait(ANSWER_TIMEOUT_S), "the loop never reached its first cycle's end"
        assert rig.loop.sup.mode == Mode.IDLE
        reply = control.call(rig.daemon.socket_path, {"cmd": "arm"}, timeout=0.5)
        k = rig.loop.k
    finally:
        release.set()
    assert not reply["ok"] and "withdrawn, not carried out" in reply["error"], reply
    end = time.monotonic() + ANSWER_TIMEOUT_S
    while rig.loop.k < k + 200:
        assert time.monotonic() < end, f"the loop ran {rig.loop.k - k} cycles once released"
        time.sleep(0.01)
    assert rig.loop.sup.mode == Mode.IDLE, "the rig armed behind the operator's back"


def test_requests_past_the_in_flight_cap_are_refused_busy_but_stop_is_still_taken(held_rig):
    """Lockstep, the loop held: MAX_IN_FLIGHT statuses wait on it; one more is refused at
    once, a `stop` is not; released, the loop answers them all."""
    rig, path = held_rig, held_rig.daemon.socket_path
    held, release = run_held(rig)
    waiting = [connected(path) for _ in range(MAX_IN_FLIGHT)]
    try:
        assert held.wait(ANSWER_TIMEOUT_S), "the loop never reached its first cycle's end"
        for s in waiting:
            s.sendall(b'{"cmd": "status"}\n')
        end = time.monotonic() + ANSWER_TIMEOUT_S
        while rig.loop.commands.qsize() < MAX_IN_FLIGHT:
            assert time.monotonic() < end, f"{rig.loop.commands.qsize()} statuses queued"
            time.sleep(0.01)
        assert "busy" in refusal(exchange(path, b'{"cmd": "status"}\n'))
        with connected(path) as stop:
            stop.sendall(b'{"cmd": "stop"}\n')
            while rig.loop.commands.qsize() < MAX_IN_FLIGHT + 1:
                assert time.monotonic() < end, "stop was not handed to the loop"
                time.sleep(0.01)
            release.set()
            stop.settimeout(ANSWER_TIMEOUT_S)
            assert json.loads(stop.recv(65536))["ok"]
        for s in waiting:
            assert json.loads(s.recv(65536))["ok"]
    finally:
        release.set()
        for s in waiting:
            s.close()


def test_stop_and_status_answer_while_an_install_verifies_and_a_second_install_is_refused(
        live_rig):
    path = live_rig.daemon.socket_path
    text = PAPER_GAINS.read_text()
    results: list[dict] = []
    installer = threading.Thread(target=lambda: results.append(control.call(
        path, {"cmd": "gains_install", "file": text, "name": "same.json"}, timeout=120)))
    installer.start()
    try:
        end = time.monotonic() + 30
        while live_rig.daemon.installer.verifier is None:
            assert installer.is_alive(), f"the install ended before it was seen: {results}"
            assert time.monotonic() < end, "no verification subprocess within 30 s"
            time.sleep(0.005)
        t0 = time.monotonic()
        assert control.call(path, {"cmd": "stop"}, timeout=2.0)["ok"]
        status_ok(path, timeout_s=2.0)
        took_s = time.monotonic() - t0
        second = control.call(path, {"cmd": "gains_install", "file": text}, timeout=2.0)
        verifying = live_rig.daemon.installer.verifier is not None
    finally:
        installer.join(timeout=130)
    assert not installer.is_alive(), "the install did not end within 130 s"
    if verifying:  # answered while the subprocess still ran
        assert not second["ok"] and "an install is in progress" in second["error"], second
    assert took_s < 1.0, f"stop and status took {took_s:.3f} s during an install"
    assert results and "ok" in results[0], results


def test_socket_at_an_existing_regular_file_is_refused_and_the_file_kept(tmp_path):
    path = tmp_path / "precious.txt"
    path.write_text("do not delete")
    with pytest.raises(UnavailableError, match="exists and is not a socket"):
        ControlServer(path, lambda r: {"ok": True}).start()
    assert path.read_text() == "do not delete"


def test_rtctl_run_with_socket_at_a_regular_file_exits_unavailable_and_deletes_nothing(
        tmp_path):
    path = tmp_path / "precious.txt"
    path.write_text("do not delete")
    r = subprocess.run([sys.executable, "-m", "rtctl.apps.cli", "run", "--embedded-sim", "--gains",
                        str(PAPER_GAINS), "--state-dir", str(tmp_path / "state"), "--socket",
                        str(path), "--no-realtime"], capture_output=True, text=True, cwd=ROOT,
                       timeout=120)
    assert r.returncode == ExitStatus.UNAVAILABLE, r.stdout + r.stderr
    assert f"control socket {path} exists and is not a socket" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr
    assert path.read_text() == "do not delete"
    assert not (tmp_path / "state" / "gains").exists()  # refused before the store was touched


# -- health: the watchdog hears the command path too ------------------------------------------
def test_watchdog_pings_stop_when_the_control_server_thread_is_gone(tmp_path, monkeypatch):
    """What systemd would hear (a datagram socket named by NOTIFY_SOCKET, as in
    tests/integration/test_service.py): pings while loop and server live, none after."""
    from rtctl.runtime.service import COMMAND_PATH_MAX_AGE_S, watchdog_ping

    from ..notify_socket import NotifySocket
    notify = NotifySocket(tmp_path / "notify.sock")
    monkeypatch.setenv("NOTIFY_SOCKET", str(notify.path))
    rig = make_rig(tmp_path, lockstep=False)
    try:
        rig.loop.watchdog = watchdog_ping(Notifier(), rig.daemon)
        rig.loop.watchdog_every = 50  # every 50 ms at 1 kHz
        rig.run_async()
        end = time.monotonic() + ANSWER_TIMEOUT_S
        while len(notify.with_("WATCHDOG=1")) < 5:
            assert time.monotonic() < end, "fewer than 5 pings in 10 s from a live daemon"
            time.sleep(0.01)
        rig.daemon.server.stop()  # the command path gone; the loop balances on
        t_dead = time.monotonic()
        time.sleep(COMMAND_PATH_MAX_AGE_S + 1.0)
        k = rig.loop.k
        time.sleep(1.0)
        assert rig.loop.k > k + 100, "the loop itself stopped: this test needs it running"
        late = [t for t, _ in notify.with_("WATCHDOG=1") if t > t_dead + 0.2]
    finally:
        rig.close()
        notify.close()
    assert late == [], f"{len(late)} pings after the control server stopped"


# -- hypothesis: whatever arrives, one JSON line with ok false, and the server lives -----------
json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=20),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner,
                                                                max_size=4),
    max_leaves=20)
bad_deadlines = (st.text(max_size=8) | st.booleans() | st.lists(st.integers(), max_size=2)
                 | st.sampled_from([float("nan"), float("inf"), -1e9, 0, 1e12]))
attack = settings(max_examples=150, deadline=None,
                  suppress_health_check=[HealthCheck.function_scoped_fixture,
                                         HealthCheck.too_slow])


@attack
@given(data=st.binary(max_size=3000))
def test_random_bytes_get_one_json_refusal_and_status_still_answers(live_rig, data):
    path = live_rig.daemon.socket_path
    refusal(exchange(path, data + b"\n"))
    status_ok(path)


@attack
@given(doc=json_values)
def test_random_json_documents_get_one_json_refusal_and_status_still_answers(live_rig, doc):
    assume(not (isinstance(doc, dict) and doc.get("cmd") in SOCKET_COMMANDS))
    path = live_rig.daemon.socket_path
    refusal(exchange(path, json.dumps(doc).encode() + b"\n"))
    status_ok(path)


@attack
@given(cmd=st.sampled_from(SOCKET_COMMANDS), deadline=bad_deadlines, extra=json_values)
def test_known_commands_with_bad_deadlines_are_refused_and_change_nothing(live_rig, cmd,
                                                                          deadline, extra):
    path = live_rig.daemon.socket_path
    before = live_rig.loop.gains, live_rig.daemon.store.versions()
    doc = {"cmd": cmd, "deadline_s": deadline, "file": extra}
    refusal(exchange(path, json.dumps(doc).encode() + b"\n"))
    status_ok(path)
    assert live_rig.loop.sup.mode not in (Mode.ARMED, Mode.RUNNING)  # no arm carried out
    assert (live_rig.loop.gains, live_rig.daemon.store.versions()) == before


def test_a_client_at_a_regular_file_or_a_stale_socket_hears_there_is_no_daemon(tmp_path):
    regular = tmp_path / "regular"
    regular.write_text("not a socket")
    with pytest.raises(control.ControlError, match=r"no rtctl daemon at .* \(not a socket\)"):
        control.call(regular, {"cmd": "status"}, timeout=1.0)
    stale = tmp_path / "stale.sock"
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.bind(str(stale))  # bound, never listening: what a daemon that died leaves
        with pytest.raises(control.ControlError, match=r"\(a stale socket: its daemon is gone"):
            control.call(stale, {"cmd": "status"}, timeout=1.0)
    assert regular.read_text() == "not a socket"
