"""The host-local bus (python-can interface `rtctl_local`): between threads and processes,
filters at the sender, order, overruns, and what is left behind."""

from __future__ import annotations

import itertools
import os
import subprocess
import sys
import textwrap
import time

import can
import pytest

from rtctl.sim.localbus import INTERFACE, LocalBus, bus_dir

_names = itertools.count()


@pytest.fixture
def channel(tmp_path, monkeypatch) -> str:
    monkeypatch.setenv("RTCTL_CAN_DIR", str(tmp_path))
    return f"t{os.getpid()}-{next(_names)}"


def frame(can_id: int, data: bytes = b"") -> can.Message:
    return can.Message(arbitration_id=can_id, data=data, is_extended_id=False)


def test_it_is_a_python_can_interface_found_by_name(channel):
    bus = can.Bus(interface=INTERFACE, channel=channel)
    try:
        assert isinstance(bus, LocalBus)
    finally:
        bus.shutdown()


def test_frames_reach_every_other_bus_once_with_the_senders_stamp(channel):
    a, b, c = (LocalBus(channel) for _ in range(3))
    try:
        before = time.time()
        a.send(frame(0x123, b"\x01\x02"))
        for bus in (b, c):
            got = bus.recv(timeout=1.0)
            assert got is not None and got.arbitration_id == 0x123
            assert bytes(got.data) == b"\x01\x02" and got.is_rx
            assert before <= got.timestamp <= time.time()
            assert bus.recv(timeout=0.05) is None  # once
        assert a.recv(timeout=0.05) is None  # not to itself
    finally:
        for bus in (a, b, c):
            bus.shutdown()


def test_filters_apply_at_the_sender_and_the_receiver(channel):
    sender = LocalBus(channel)
    picky = LocalBus(channel, can_filters=[{"can_id": 0x181, "can_mask": 0x7FF}])
    try:
        for cob in (0x080, 0x181, 0x701, 0x182):
            sender.send(frame(cob))
        assert picky.recv(timeout=1.0).arbitration_id == 0x181
        assert picky.recv(timeout=0.05) is None
        assert len(picky._inbox) == 0  # the others never left the sender
    finally:
        sender.shutdown()
        picky.shutdown()


def test_a_handler_in_the_sender_answers_before_send_returns_and_after_everyone_has_it(
        channel):
    loop, observer, device = LocalBus(channel), LocalBus(channel), LocalBus(channel)
    device.handle_in_sender(lambda m: device.send(frame(0x181, bytes(m.data))))
    try:
        assert loop.peers_handle_in_sender
        loop.send(frame(0x080, b"\x07"))
        answer = loop.recv(timeout=0)  # already here: no wait
        assert answer is not None and answer.arbitration_id == 0x181
        assert bytes(answer.data) == b"\x07"
        # The observer saw the SYNC before its answer, as on a bus.
        seen = [observer.recv(timeout=1.0).arbitration_id for _ in range(2)]
        assert seen == [0x080, 0x181]
        device.handle_in_sender(None)
        assert not loop.peers_handle_in_sender
    finally:
        for bus in (loop, observer, device):
            bus.shutdown()


def test_frames_cross_processes_both_ways(channel, tmp_path):
    here = LocalBus(channel)
    echo = textwrap.dedent(f"""
        import can
        bus = can.Bus(interface={INTERFACE!r}, channel={channel!r})
        print("up", flush=True)
        for _ in range(50):
            msg = bus.recv(timeout=10)
            bus.send(can.Message(arbitration_id=msg.arbitration_id + 1, data=msg.data,
                                 is_extended_id=False))
        bus.shutdown()
    """)
    env = {**os.environ, "RTCTL_CAN_DIR": str(tmp_path)}
    proc = subprocess.Popen([sys.executable, "-c", echo], stdout=subprocess.PIPE, text=True,
                            env=env)
    try:
        assert proc.stdout.readline().strip() == "up"
        got = []
        for k in range(50):
            here.send(frame(0x200, bytes([k])))
            msg = here.recv(timeout=5)
            assert msg is not None, f"no answer to frame {k} from the other process"
            got.append((msg.arbitration_id, msg.data[0]))
        assert got == [(0x201, k) for k in range(50)]
        assert proc.wait(timeout=10) == 0
    finally:
        proc.kill()
        here.shutdown()


def test_a_peer_that_does_not_read_loses_frames_and_never_blocks_the_sender(channel, tmp_path):
    sleeper = textwrap.dedent(f"""
        import can, time
        bus = can.Bus(interface={INTERFACE!r}, channel={channel!r})
        print("up", flush=True)
        time.sleep(30)
    """)
    env = {**os.environ, "RTCTL_CAN_DIR": str(tmp_path)}
    proc = subprocess.Popen([sys.executable, "-c", sleeper], stdout=subprocess.PIPE, text=True,
                            env=env)
    sender = None
    try:
        assert proc.stdout.readline().strip() == "up"
        sender = LocalBus(channel)
        t0 = time.monotonic()
        for k in range(20_000):
            sender.send(frame(0x181, k.to_bytes(4, "little")))
        assert time.monotonic() - t0 < 10  # never blocked on the full queue
        assert sender.overruns > 0
    finally:
        proc.kill()
        proc.wait()
        if sender is not None:
            sender.shutdown()


def test_shutdown_leaves_nothing_and_a_dead_processs_socket_is_cleared(channel, tmp_path):
    env = {**os.environ, "RTCTL_CAN_DIR": str(tmp_path)}
    code = f"import can, os; can.Bus(interface={INTERFACE!r}, channel={channel!r}); os._exit(0)"
    subprocess.run([sys.executable, "-c", code], env=env, check=True, timeout=30)
    stale = list(bus_dir(channel).iterdir())
    assert len(stale) == 1  # its socket file, its owner gone without shutdown
    bus = LocalBus(channel)
    assert not stale[0].exists()  # refused, so removed
    bus.shutdown()
    assert not bus_dir(channel).exists()
    with pytest.raises(can.CanOperationError):
        bus.send(frame(0x080))


def test_a_channel_name_is_a_plain_name():
    for bad in ("", "a/b", "..", "."):
        with pytest.raises(ValueError, match="plain name"):
            bus_dir(bad)


def test_malformed_packets_from_a_peer_are_ignored_and_its_next_frame_read(channel):
    import socket
    import struct

    from rtctl.sim.localbus import FRAME, KIND_FRAME, KIND_HELLO
    bus = LocalBus(channel)
    raw = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    try:
        raw.connect(bus.path)
        for junk in (b"\xff", b"\x00", bytes([KIND_FRAME]) + b"\x01\x02",
                     bytes([KIND_HELLO]) + struct.pack("<i", 2**31 - 1),
                     bytes([KIND_HELLO]) + b"\x01"):
            raw.send(junk)
        raw.send(FRAME.pack(KIND_FRAME, 1.5, 0x181, 0) + b"\x01\x02")
        got = bus.recv(timeout=2.0)
        assert got is not None and got.arbitration_id == 0x181 and got.timestamp == 1.5
        raw.close()  # a peer that goes away: dropped, nothing raised
        assert bus.recv(timeout=0.1) is None
    finally:
        raw.close()
        bus.shutdown()
