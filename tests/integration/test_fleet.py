"""A fleet on one host: three simulated rigs (lockstep `rtctl run --embedded-sim` daemons),
each a Zenoh client of one router (`rtctl router`, a router-mode session of the Python
package) on loopback, and `rtctl watch` with no --rig seeing them join, run and leave."""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh

from rtctl.errors import ExitStatus
from rtctl.telemetry import keyspace

from ..zenoh_peer import free_port
from .fleet import START_S, Lines, cli, ctrl_c, start_rig, start_router

RIGS = ("rig-a", "rig-b", "rig-c")

pytestmark = pytest.mark.slow


def router_and_watcher(procs: list[subprocess.Popen], *watch_args: str,
                       router_args: tuple[str, ...] = ()
                       ) -> tuple[str, subprocess.Popen, Lines]:
    """A router, and `rtctl watch` of every rig through it, connected."""
    router = start_router(procs, *router_args)
    # -X faulthandler: a watcher that does not stop on Ctrl-C shows where it hangs (`ctrl_c`).
    watch = [sys.executable, "-X", "faulthandler", *cli("watch", "--connect", router,
                                                          "--seconds", "600", *watch_args)[1:]]
    procs.append(w := subprocess.Popen(watch,
                                       stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                       text=True))
    watched = Lines(w, "rtctl watch")
    watched.wait_for(rf"watching every rig via {router}", 30)
    return router, w, watched


def test_rtctl_watch_sees_three_rigs_through_one_router_and_one_leaving(tmp_path, procs):
    # The watcher first: it must wait for rigs that are not up yet.
    router, w, watched = router_and_watcher(procs)
    rigs = {name: start_rig(tmp_path, name, router) for name in RIGS}
    procs.extend(rigs.values())
    for name in RIGS:
        watched.wait_for(rf"^rig {name} is up$", START_S)
        row = watched.wait_for(rf"^{name} +(IDLE|ARMED|RUNNING) .*x_c .* m .*cycles \d+", START_S)
        assert "FAULT" not in row, row

    # The queryables answer on concrete keys, with their encoding.
    with zenoh.open(zenoh.Config.from_json5(keyspace.client_config(router))) as s:
        replies = [r.ok for r in s.get("rtctl/**", timeout=10) if r.ok is not None]
        got = {str(x.key_expr): x for x in replies}
        for name in RIGS:
            status = got[f"rtctl/{name}/status"]
            assert str(status.encoding) == "application/json;rtctl.Status"
            assert json.loads(status.payload.to_bytes())["rig"] == name
            gains = json.loads(got[f"rtctl/{name}/gains"].payload.to_bytes())
            assert gains["name"], gains
            config = json.loads(got[f"rtctl/{name}/config"].payload.to_bytes())
            assert f'name = "{name}"' in config["toml"]
        assert not [k for k in got if "*" in k], got
        live = sorted(str(x.ok.key_expr) for x in s.liveliness().get(keyspace.RIGS, timeout=10)
                      if x.ok is not None)
        assert live == [f"rtctl/{n}" for n in RIGS]

    rigs["rig-b"].send_signal(signal.SIGTERM)
    assert rigs["rig-b"].wait(timeout=60) == ExitStatus.OK, rigs["rig-b"].stderr.read()
    watched.wait_for(r"^rig rig-b left$", 30)
    watched.wait_for(r"^rig-b +GONE", 30)
    # The other two go on.
    seen = len(watched.lines)
    for name in ("rig-a", "rig-c"):
        end = time.monotonic() + 30
        while not any(re.match(rf"{name} +(ARMED|RUNNING|IDLE) ", ln)
                      for ln in watched.lines[seen:]):
            assert time.monotonic() < end, f"no new row of {name} after rig-b left"
            time.sleep(0.2)
    assert ctrl_c(w, "rtctl watch") == ExitStatus.OK, w.stderr.read()
    print("rtctl watch printed, last lines:\n" + "\n".join(watched.lines[-12:]))


def test_rtctl_watch_waits_for_a_router_that_is_not_up_and_says_so(tmp_path):
    router = f"tcp/127.0.0.1:{free_port()}"
    r = subprocess.run(cli("watch", "--connect", router, "--seconds", "3"),
                       capture_output=True, text=True, timeout=60)
    assert f"waiting for the Zenoh router at {router}" in r.stdout, r.stdout
    assert r.returncode == ExitStatus.FAILED, r.stderr
    assert f"no status from every rig via {router}" in r.stderr
    assert "Traceback" not in r.stderr


@pytest.mark.parametrize("endpoint", ["127.0.0.1:7447", "tcp", ""])
def test_rtctl_watch_refuses_a_malformed_endpoint(endpoint):
    r = subprocess.run(cli("watch", "--connect", endpoint, "--seconds", "1"),
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == ExitStatus.BAD_INPUT, (r.stdout, r.stderr)
    assert f"--connect {endpoint!r}" in r.stderr and "Traceback" not in r.stderr


def test_a_router_with_a_malformed_listen_endpoint_is_bad_input():
    r = subprocess.run(cli("router", "--listen", "7447"), capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == ExitStatus.BAD_INPUT, r.stderr
    assert "rtctl router: --listen 7447: Endpoints must be of the form" in r.stderr


def test_a_second_router_on_a_taken_port_exits_unavailable(procs):
    router = start_router(procs)
    again = subprocess.run(cli("router", "--listen", router), capture_output=True, text=True,
                           timeout=60)
    assert again.returncode == ExitStatus.UNAVAILABLE, again.stderr
    assert f"cannot listen on {router}" in again.stderr and "Traceback" not in again.stderr


def test_what_other_clients_put_under_rtctl_does_not_stop_the_view(procs):
    """Anyone on the router may publish under rtctl/: rtctl watch names what it ignores,
    once per rig and kind, and goes on showing the rigs that are rtctl's."""
    router, w, watched = router_and_watcher(procs)
    good = {"t_s": 1.0, "rig": "ok", "mode": "IDLE", "cause": "NONE", "x_c_m": 0.0,
            "theta_rad": 0.0, "torque_cmd_Nm": 0.0, "xPx": 0.5, "wake_error_p50_us": 3.0,
            "wake_error_p99_us": 9.0, "cycles": 7, "dropped_records": 0}
    with zenoh.open(zenoh.Config.from_json5(keyspace.client_config(router))) as s:
        token = s.liveliness().declare_token("rtctl/evil")
        watched.wait_for("^rig evil is up$", 30)
        for payload in (b"\xff\xfe", b"[1, 2]", b'{"mode": 3}', json.dumps(
                {**good, "cycles": "many"}).encode(), b"null", b"[" * 100_000):
            s.put("rtctl/evil/status", payload)
            s.put("rtctl/evil/events", payload)
        # Behind 200 kB of junk a message may meet a full queue, which zenoh's default drops:
        # what is asserted is that the view goes on, so the good ones are sent to arrive.
        block = zenoh.CongestionControl.BLOCK
        s.put("rtctl/ok/status", json.dumps(good).encode(), congestion_control=block)
        s.put("rtctl/ok/events", json.dumps({"t_s": 2.0, "kind": "mode",
                                             "text": "\x1b[2Jcleared"}).encode(),
              congestion_control=block)
        watched.wait_for(r"^ok: event t=2\.000 s mode: \?\[2Jcleared$", 30)
        watched.wait_for(r"^ok +IDLE +x_c \+0\.0000 m .*cycles 7 dropped 0", 30)
        token.undeclare()
        watched.wait_for("^rig evil left$", 30)
    assert ctrl_c(w, "rtctl watch") == ExitStatus.OK
    out, err = "\n".join(watched.lines), w.stderr.read()
    assert "Traceback" not in out + err, out + err
    refused = sorted(ln for ln in watched.lines if "messages that are not rtctl's" in ln)
    assert [ln.split(" messages")[0] for ln in refused] == ["evil: ignoring event",
                                                             "evil: ignoring status"], refused
    assert not re.search(r"^evil +[A-Z]+ +x_c", out, re.M)
    assert "\x1b" not in out  # no escape sequence from another client reaches the terminal


GOOD_STATUS = {"t_s": 1.0, "mode": "IDLE", "cause": "NONE", "x_c_m": 0.0, "theta_rad": 0.0,
               "torque_cmd_Nm": 0.0, "xPx": 0.5, "wake_error_p50_us": 3.0,
               "wake_error_p99_us": 9.0, "cycles": 7, "dropped_records": 0}


def test_rtctl_watch_keeps_at_most_max_rigs_rows_and_forgets_the_gone(procs):
    """Ten rigs' tokens and statuses (another client's, as a flood of forged names would be)
    to a watcher of --max-rigs 3: three rows; the rest counted ignored; a rig gone over
    --forget-after-s loses its row, and a newcomer takes the row of the one gone longest."""
    router, w, watched = router_and_watcher(procs, "--max-rigs", "3", "--forget-after-s", "2")
    block = zenoh.CongestionControl.BLOCK
    with zenoh.open(zenoh.Config.from_json5(keyspace.client_config(router))) as s:
        def status(name: str) -> None:
            s.put(f"rtctl/{name}/status", json.dumps({**GOOD_STATUS, "rig": name}).encode(),
                  congestion_control=block)

        tokens = {}
        for name in ("r0", "r1", "r2"):
            tokens[name] = s.liveliness().declare_token(f"rtctl/{name}")
            watched.wait_for(f"^rig {name} is up$", 30)
        for name in (f"r{i}" for i in range(3, 10)):
            tokens[name] = s.liveliness().declare_token(f"rtctl/{name}")
            status(name)
        watched.wait_for(r"^ignored so far: 14 messages of rigs beyond --max-rigs 3", 30)
        tokens.pop("r0").undeclare()
        watched.wait_for("^rig r0 left$", 30)
        watched.wait_for("^rig r0 forgotten: gone over 2 s$", 30)
        status("r3")
        watched.wait_for("^rig r3 is up$", 30)
        tokens.pop("r1").undeclare()
        watched.wait_for("^rig r1 left$", 30)
        status("r4")
        watched.wait_for("^rig r1 forgotten \\(gone longest\\) to make room for r4: "
                         "--max-rigs 3$", 30)
        watched.wait_for("^rig r4 is up$", 30)
        for token in tokens.values():
            token.undeclare()
    assert ctrl_c(w, "rtctl watch") == ExitStatus.OK, w.stderr.read()
    out = "\n".join(watched.lines)
    assert "Traceback" not in out, out
    shown = {ln.split()[0] for ln in watched.lines if re.match(r"^r\d +(IDLE|UP|GONE)", ln)}
    assert shown <= {"r0", "r1", "r2", "r3", "r4"}, shown
    for name in (f"r{i}" for i in range(5, 10)):
        assert f"rig {name} is up" not in out, out


def test_behind_a_router_with_credentials_nobody_speaks_for_another_rig(tmp_path, procs):
    """`rtctl router --credentials`: rig-a logs in as rig-a and is seen; mallory, logged in,
    forges rig-a's status and events and a token of rig-z, which the router drops, while
    what it says under its own name arrives (so the silence is the access control, not a
    delay); a watcher without a login is refused."""
    creds = tmp_path / "credentials"
    creds.write_text("rig-a:pa\nmallory:pm\nwatch:pw\n")
    (tmp_path / "watch.password").write_text("pw\n")
    router, w, watched = router_and_watcher(
        procs, "--user", "watch", "--password-file", str(tmp_path / "watch.password"),
        router_args=("--credentials", str(creds)))
    procs.append(start_rig(tmp_path, "rig-a", router, ("rig-a", "pa")))
    watched.wait_for("^rig rig-a is up$", START_S)
    watched.wait_for(r"^rig-a +(IDLE|ARMED|RUNNING) .*x_c .* m .*cycles \d+", START_S)
    block = zenoh.CongestionControl.BLOCK
    with zenoh.open(zenoh.Config.from_json5(keyspace.client_config(router, ("mallory", "pm")))
                    ) as s:
        forged = json.dumps({**GOOD_STATUS, "rig": "rig-a", "mode": "FAULT",
                             "cycles": 424242}).encode()
        s.put("rtctl/rig-a/status", forged, congestion_control=block)
        s.put("rtctl/rig-a/events", json.dumps({"t_s": 1.0, "kind": "mode",
                                                "text": "forged by mallory"}).encode(),
              congestion_control=block)
        token = s.liveliness().declare_token("rtctl/rig-z")
        s.put("rtctl/mallory/status", json.dumps({**GOOD_STATUS, "cycles": 777}).encode(),
              congestion_control=block)
        watched.wait_for(r"^mallory +IDLE .*cycles 777", 30)
        time.sleep(2 * 1.0)  # two of the watcher's drawings in a pipe, after mallory's own
        token.undeclare()
    assert ctrl_c(w, "rtctl watch") == ExitStatus.OK, w.stderr.read()
    out = "\n".join(watched.lines)
    assert "424242" not in out and "forged by mallory" not in out, out
    assert "rig rig-z" not in out, out
    assert not re.search(r"^rig-a +FAULT", out, re.M), out
    anonymous = subprocess.run(cli("watch", "--connect", router, "--seconds", "3"),
                               capture_output=True, text=True, timeout=60)
    assert anonymous.returncode == ExitStatus.FAILED, anonymous.stderr
    assert "refuses a wrong or missing --user login" in anonymous.stdout, anonymous.stdout
    assert "Traceback" not in anonymous.stdout + anonymous.stderr


def certificates(where: Path) -> tuple[Path, Path, Path]:
    """A CA and the router's certificate for 127.0.0.1 signed by it (openssl): ca, cert, key."""
    ca, ca_key, cert, key = (where / n for n in ("ca.pem", "ca.key", "router.pem", "router.key"))
    (where / "ext").write_text("subjectAltName=IP:127.0.0.1\n")
    for args in (["req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", ca_key, "-out", ca,
                  "-days", "2", "-subj", "/CN=rtctl-test-ca"],
                 ["req", "-newkey", "rsa:2048", "-nodes", "-keyout", key, "-out",
                  where / "router.csr", "-subj", "/CN=127.0.0.1"],
                 ["x509", "-req", "-in", where / "router.csr", "-CA", ca, "-CAkey", ca_key,
                  "-CAcreateserial", "-out", cert, "-days", "2", "-extfile", where / "ext"]):
        subprocess.run(["openssl", *map(str, args)], check=True, capture_output=True, timeout=60)
    return ca, cert, key


def test_a_router_on_tls_is_watched_with_its_ca_and_not_without(tmp_path, procs):
    """`rtctl router --tls-certificate --tls-key` on a tls/ endpoint: a rig's session and
    `rtctl watch --tls-root-ca` reach it; a watcher that lacks the CA never does."""
    ca, cert, key = certificates(tmp_path)
    router = f"tls/127.0.0.1:{free_port()}"
    procs.append(r := subprocess.Popen(cli("router", "--listen", router, "--tls-certificate",
                                           str(cert), "--tls-key", str(key)),
                                       stdout=subprocess.PIPE, text=True))
    Lines(r, "rtctl router").wait_for("listening on", 30)
    procs.append(w := subprocess.Popen(cli("watch", "--connect", router, "--seconds", "600",
                                           "--tls-root-ca", str(ca)),
                                       stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
    watched = Lines(w, "rtctl watch")
    watched.wait_for(f"watching every rig via {router}", 30)
    with zenoh.open(zenoh.Config.from_json5(keyspace.client_config(router, root_ca=str(ca)))
                    ) as s:
        s.put("rtctl/rig-t/status", json.dumps({**GOOD_STATUS, "cycles": 4242}).encode(),
              congestion_control=zenoh.CongestionControl.BLOCK)
        watched.wait_for(r"^rig-t +IDLE .*cycles 4242", 30)
    assert ctrl_c(w, "rtctl watch") == ExitStatus.OK, w.stderr.read()
    blind = subprocess.run(cli("watch", "--connect", router, "--seconds", "3"),
                           capture_output=True, text=True, timeout=60)
    assert blind.returncode == ExitStatus.FAILED, blind.stderr
    assert f"waiting for the Zenoh router at {router}" in blind.stdout, blind.stdout
    assert "Traceback" not in blind.stdout + blind.stderr
