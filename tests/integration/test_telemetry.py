"""Telemetry off the hot path: Zenoh to another process, MCAP on disk, and the loop
untouched when telemetry stops, crashes, stalls or runs out of disk."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from rtctl.telemetry.recorder import read_recording
from rtctl.telemetry.report import info, plot
from rtctl.vocabulary import Mode

from ..zenoh_peer import free_port, zenoh_json5

HERE = Path(__file__).parent


def telemetry_rig(rig_factory, tmp_path, port=None, **kw):
    tele = {"zenoh_config": zenoh_json5(port) if port else "", "record": True,
            "record_dir": str(tmp_path / "rec"), "chunk_kb": 32.0}
    return rig_factory(telemetry=tele, **kw)


def wait_for(pred, timeout=20.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.05)
    return False


def loop_clean(rig, records) -> None:
    assert (np.diff(records["seq"]) == 1).all()
    assert (records["flags"] & 7 == 0).all()
    assert rig.loop.sup.mode == Mode.RUNNING and rig.loop.stats.late == 0


def test_zenoh_subscriber_in_another_process_gets_every_cycle(rig_factory, tmp_path):
    port = free_port()
    rig = telemetry_rig(rig_factory, tmp_path, port)
    out = tmp_path / "heard.json"
    listener = subprocess.Popen([sys.executable, str(HERE / "zenoh_listener.py"),
                                 f"tcp/127.0.0.1:{port}", "sim", "4", str(out)],
                                stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    assert listener.stdout.readline().strip() == "ready"
    time.sleep(0.5)  # the subscription reaches the rig's peer
    assert rig.request("arm")["ok"]
    rig.run(3000)
    listener.wait(timeout=60)
    heard = json.loads(out.read_text())
    seqs = heard["seqs"]
    assert len(seqs) >= 2900
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))  # every cycle, in order
    assert heard["status"] and heard["status"][-1]["rig"] == "sim"
    assert any("ARMED -> RUNNING" in e["text"] for e in heard["events"])
    assert json.loads(heard["gains"][0])["name"] == "paper-K-star"
    # The puts changed nothing: the rig kept running, no command arrived.
    records = rig.run(200)
    assert rig.loop.sup.mode == Mode.RUNNING and records["mode"][-1] == Mode.RUNNING


def test_recording_holds_every_cycle(rig_factory, tmp_path):
    rig = telemetry_rig(rig_factory, tmp_path)
    assert rig.request("arm")["ok"]
    records = rig.run(5000)
    rig.daemon.telemetry.stop()
    path = rig.daemon.telemetry.recording
    msgs = list(read_recording(path))
    states = [m["seq"] for topic, _, m in msgs if topic == "/state"]
    assert states == list(records["seq"])
    assert sum(1 for topic, _, _ in msgs if topic == "/command") == len(records)
    assert "faults: 0" in info(path)
    png = plot(path, tmp_path / "run.png")
    assert png.stat().st_size > 20_000 and png.read_bytes()[:4] == b"\x89PNG"


def test_killed_recorder_loses_at_most_the_open_chunk(rig_factory, tmp_path):
    rig = telemetry_rig(rig_factory, tmp_path)
    assert rig.request("arm")["ok"]
    rig.run(4000)
    tele = rig.daemon.telemetry
    path = Path(tele.recording)
    assert wait_for(lambda: path.stat().st_size > 100_000)
    tele._stop.set()  # no restart: we want to look at the dead one's file
    os.kill(tele.proc.pid, signal.SIGKILL)
    tele.proc.wait()
    msgs = list(read_recording(path))
    seqs = [m["seq"] for topic, _, m in msgs if topic == "/state"]
    assert len(seqs) > 1000
    assert seqs == list(range(1, len(seqs) + 1))  # everything before the cut, no holes
    # What the killed process had not flushed is less than one 32 kB chunk of messages.
    assert 4000 - len(seqs) < 2500


def test_loop_unaffected_when_telemetry_dies_and_restarts(rig_factory, tmp_path):
    rig = telemetry_rig(rig_factory, tmp_path)
    assert rig.request("arm")["ok"]
    rig.run(500)
    tele = rig.daemon.telemetry
    first = tele.proc.pid
    os.kill(first, signal.SIGKILL)
    records = rig.run(3000)
    assert wait_for(lambda: tele.restarts == 1 and tele.proc.poll() is None)
    assert tele.proc.pid != first
    loop_clean(rig, records)


def test_loop_unaffected_when_telemetry_stalls(rig_factory, tmp_path):
    rig = telemetry_rig(rig_factory, tmp_path)
    assert rig.request("arm")["ok"]
    rig.run(500)
    pid = rig.daemon.telemetry.proc.pid
    os.kill(pid, signal.SIGSTOP)  # a stalled reader: it must not hold the writer back
    try:
        records = rig.run(3000)
    finally:
        os.kill(pid, signal.SIGCONT)
    loop_clean(rig, records)


@pytest.mark.skipif(os.geteuid() != 0, reason="mounting a tiny tmpfs needs root")
def test_loop_unaffected_when_the_disk_is_full(rig_factory, tmp_path):
    full = tmp_path / "full"
    full.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(full)]).returncode:
        pytest.skip("cannot mount a tmpfs here")
    try:
        rig = rig_factory(telemetry={"zenoh_config": "", "record": True,
                                     "record_dir": str(full), "chunk_kb": 16.0})
        assert rig.request("arm")["ok"]
        records = rig.run(4000)
        loop_clean(rig, records)
        assert wait_for(lambda: rig.daemon.telemetry.proc.poll() is None)
    finally:
        rig.close()
        subprocess.run(["umount", str(full)])


def test_rtctl_watch_shows_a_live_run(rig_factory, tmp_path):
    port = free_port()
    rig = telemetry_rig(rig_factory, tmp_path, port)
    watcher = subprocess.Popen([sys.executable, "-m", "rtctl.apps.cli", "watch", "--connect",
                                f"tcp/127.0.0.1:{port}", "--seconds", "120"],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    first = watcher.stdout.readline()  # subscribed: the ARMED -> RUNNING event is heard
    assert first.startswith(f"watching every rig via tcp/127.0.0.1:{port}"), first
    time.sleep(0.5)  # the subscription reaches the rig's peer
    assert rig.request("arm")["ok"]
    rig.run(2000)
    time.sleep(1.0)  # the last status (10 Hz of wall time) reaches the watcher
    watcher.send_signal(signal.SIGINT)
    # Not communicate(): it reads the pipe itself, and what readline() above already
    # buffered (the join, when it came in the same read as the first line) would be lost.
    out, err = watcher.stdout.read(), watcher.stderr.read()
    watcher.wait(timeout=60)
    assert watcher.returncode == 0, err
    assert "rig sim is up" in out, out
    assert re.search(r"^sim +RUNNING .*x_c .*x'Px", out, re.M), out
    # Events are dated in UTC, beside the loop's own clock.
    utc = r"20\d\d-\d\d-\d\dT\d\d:\d\d:\d\d\.\d{3}Z"
    assert re.search(rf"^sim: event at {utc} \(t=.* s\) mode: mode ARMED -> RUNNING", out,
                     re.M), out
