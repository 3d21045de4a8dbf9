"""Telemetry faults never block start-up or stop, and never leave a recording unreadable:
an unwritable recordings directory, a full disk, the directory deleted mid-run."""

from __future__ import annotations

import logging
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from rtctl.ring import Ring, RingWriter
from rtctl.runtime.control import call
from rtctl.telemetry.process import RECORDING_RETRY_S, Telemetry

from ..conftest import PAPER_GAINS, ROOT
from ..notify_socket import NotifySocket

# Zenoh on loopback at a port of its own choosing: the telemetry process as in production,
# without a fixed port that other runs on this machine may hold.
ZENOH_INLINE = ('{ mode: "peer", listen: { endpoints: ["tcp/127.0.0.1:0"] }, '
                "scouting: { multicast: { enabled: false }, gossip: { enabled: false } } }")


def wait_until(what: str, cond: Callable[[], bool], timeout_s: float,
               step: Callable[[], None] = lambda: time.sleep(0.05)) -> None:
    end = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > end:
            pytest.fail(f"timed out after {timeout_s:g} s waiting for {what}")
        step()


@contextmanager
def mounted_tmpfs(where: Path, options: str) -> Iterator[Path]:
    if os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root")
    where.mkdir(parents=True, exist_ok=True)
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(where)],
                       capture_output=True, text=True, timeout=30)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.strip()}")
    try:
        yield where
    finally:
        subprocess.run(["umount", "-l", str(where)], capture_output=True, timeout=30)


@contextmanager
def unwritable_dir(where: Path) -> Iterator[Path]:
    """A directory this process cannot write: read-only mount as root (root ignores modes)."""
    if os.geteuid() == 0:
        with mounted_tmpfs(where, "ro,size=64k") as d:
            yield d
    else:
        where.mkdir()
        where.chmod(0o500)
        try:
            yield where
        finally:
            where.chmod(0o700)


@pytest.mark.realtime
def test_unwritable_recordings_directory_still_starts_ready_and_stops_on_sigterm(tmp_path):
    with unwritable_dir(tmp_path / "ro") as ro:
        config = tmp_path / "sim.toml"
        config.write_text((ROOT / "configs/sim.toml").read_text().replace(
            'zenoh_config = "zenoh-loopback.json5"',
            f"zenoh_config = '{ZENOH_INLINE}'\nrecord_dir = \"{ro}\""))
        notify = NotifySocket(tmp_path / "notify.sock")
        control = tmp_path / "c.sock"
        log_path = tmp_path / "daemon.log"
        with open(log_path, "w") as log_file:
            proc = subprocess.Popen(
                [sys.executable, "-m", "rtctl.apps.cli", "run", "--config", str(config),
                 "--embedded-sim", "--gains", str(PAPER_GAINS), "--state-dir",
                 str(tmp_path / "state"), "--socket", str(control), "--no-realtime"],
                env={**os.environ, "NOTIFY_SOCKET": str(notify.path)}, cwd=ROOT,
                stdout=log_file, stderr=subprocess.STDOUT)
        try:
            wait_until("READY=1 with the recordings directory unwritable",
                       lambda: notify.heard("READY=1") or proc.poll() is not None, 60)
            assert notify.heard("READY=1"), log_path.read_text()
            reply = call(control, {"cmd": "status"}, timeout=10)
            assert reply["ok"], reply
            proc.send_signal(signal.SIGTERM)
            try:
                rc = proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                pytest.fail("SIGTERM did not end the daemon within 30 s:\n" + log_path.read_text())
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait(timeout=10)
            notify.close()
    out = log_path.read_text()
    assert rc == 0, out
    assert "Traceback" not in out, out
    assert "event=recording state=off: recording off:" in out, out
    assert f"({ro})" in out or str(ro) in out, out
    assert "event=signal signal=SIGTERM action=controlled_stop" in out


# -- the telemetry process's own code, driven record by record ----------------------------
class Feed:
    """The loop's side of the ring, writing plausible cycles, and the telemetry reading it."""

    def __init__(self, tmp: Path, record_dir: Path) -> None:
        self.ring = Ring.create(1 << 14)
        self.writer = RingWriter(self.ring)
        (tmp / "gains").mkdir(exist_ok=True)
        self.tele = Telemetry(self.ring, "hostile", None, record_dir, tmp / "gains",
                              chunk_bytes=16 << 10)
        self.rng = np.random.default_rng(0)
        self.k = 0

    def cycles(self, n: int) -> None:
        for _ in range(n):
            self.k += 1
            noise = self.rng.normal(size=11)  # t_s aside, the doubles up to xPx
            self.writer.write(self.k * 1e-3, *noise, 10.0, 50.0, 8.0, 20.0, 0x27, 0x0F, 3, 0,
                              0, 0)
        self.tele.step()

    def close(self) -> None:
        self.tele.close()
        self.ring.close()


def events(caplog: pytest.LogCaptureFixture, text: str) -> list[str]:
    return [r.getMessage() for r in caplog.records
            if r.name == "rtctl.telemetry" and text in r.getMessage()]


def read_back(path: Path) -> list[int]:
    """The /state seqs of a file, with the official reader (footer, summary or not)."""
    import json
    with open(path, "rb") as f:
        return [json.loads(m.data)["seq"] for _s, c, m in make_reader(f).iter_messages()
                if c.topic == "/state"]


def test_disk_full_ends_the_file_readable_and_a_new_file_starts_when_space_returns(
        tmp_path, caplog):
    caplog.set_level(logging.INFO, logger="rtctl.telemetry")
    with mounted_tmpfs(tmp_path / "small", "size=2m") as disk:
        filler = disk / "filler"
        with open(filler, "wb") as f:  # leave ~300 kB: the recording fills it
            os.posix_fallocate(f.fileno(), 0, (2 << 20) - (300 << 10))
        feed = Feed(tmp_path, disk / "rec")
        try:
            first = feed.tele.start_recording()
            assert first.startswith("recording to "), first
            first_file = Path(first.removeprefix("recording to "))
            wait_until("the disk-full event", lambda: events(caplog, "recording stopped"),
                       60, lambda: feed.cycles(200))
            [stopped] = events(caplog, "recording stopped")
            assert "No space left on device" in stopped and str(first_file) in stopped
            assert "closed and readable" in stopped
            seqs = read_back(first_file)  # closed, footer in place: the official reader
            assert len(seqs) > 500 and seqs == list(range(1, len(seqs) + 1))
            feed.cycles(200)  # still full: no new file, no second event
            assert len(events(caplog, "recording stopped")) == 1
            filler.unlink()
            wait_until("recording resumed after space returned",
                       lambda: events(caplog, "recording resumed"), 10 * RECORDING_RETRY_S,
                       lambda: (feed.cycles(50), time.sleep(0.05)))
            assert len(feed.tele.recorder.files) == 2
            feed.cycles(500)
        finally:
            feed.close()
        second = feed.tele.recorder.files[-1]
        assert second != first_file
        with open(second, "rb") as f:
            summary = make_reader(f).get_summary()  # a normal close: summary and all
        assert summary is not None and summary.statistics.message_count > 1000
        after = read_back(second)
        assert after and after[0] > seqs[-1] and after == list(range(after[0], after[-1] + 1))
        assert not list(disk.glob(".*.reserve"))  # the reserve went with the file


def test_deleted_recordings_directory_is_said_and_recording_resumes(tmp_path, caplog):
    caplog.set_level(logging.INFO, logger="rtctl.telemetry")
    record_dir = tmp_path / "rec"
    feed = Feed(tmp_path, record_dir)
    try:
        assert feed.tele.start_recording().startswith("recording to ")
        feed.cycles(500)
        shutil.rmtree(record_dir)
        wait_until("the deleted-file event", lambda: events(caplog, "was deleted"),
                   10 * RECORDING_RETRY_S, lambda: (feed.cycles(50), time.sleep(0.05)))
        assert events(caplog, "recording resumed")
        feed.cycles(500)
    finally:
        feed.close()
    [second] = list(record_dir.glob("*.mcap"))
    assert len(read_back(second)) > 500


def test_recordings_directory_that_cannot_be_recreated_says_recording_stopped(
        tmp_path, caplog):
    caplog.set_level(logging.INFO, logger="rtctl.telemetry")
    record_dir = tmp_path / "rec"
    feed = Feed(tmp_path, record_dir)
    try:
        assert feed.tele.start_recording().startswith("recording to ")
        feed.cycles(300)
        shutil.rmtree(record_dir)
        record_dir.write_text("a file where the directory was")
        wait_until("recording stopped", lambda: events(caplog, "cannot start a new file"),
                   10 * RECORDING_RETRY_S, lambda: (feed.cycles(50), time.sleep(0.05)))
        assert events(caplog, "was deleted")
        feed.cycles(300)  # the loop's records still flow; said once, not each second
        assert len(events(caplog, "cannot start a new file")) == 1
    finally:
        feed.close()
