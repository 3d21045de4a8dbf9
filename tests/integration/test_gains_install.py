"""`gains install` into a running daemon: bad files refused with nothing changed, a good
one swapped while RUNNING without a missed cycle, rollback, and the control socket's CLI."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import numpy as np
import pytest

from rtctl.design import gains
from rtctl.errors import ExitStatus
from rtctl.runtime import control
from rtctl.runtime.estimator import Estimator, Observer
from rtctl.vocabulary import Mode

from ..conftest import PAPER_GAINS, ROOT

pytest.importorskip("rtctl.design.synth")


@pytest.fixture(scope="module")
def our_gains(tmp_path_factory):
    from rtctl.apps.cli import main
    path = tmp_path_factory.mktemp("gains") / "K.json"
    assert main(["gains", "synth", "-o", str(path)]) == 0
    return path


@pytest.fixture(scope="module")
def our_fd_gains(tmp_path_factory):
    """Ours with the paper's finite differences: valid at any rate its loop is stable at
    (an observer is valid only at the rate it was designed for)."""
    from rtctl.apps.cli import main
    path = tmp_path_factory.mktemp("gains") / "K-fd.json"
    assert main(["gains", "synth", "--estimator", "finite_difference", "-o", str(path)]) == 0
    return path


def running_rig(rig_factory, gains_path=PAPER_GAINS, **tables):
    rig = rig_factory(gains=gains_path, **tables)
    rig.run_async()
    assert rig.loop.request("arm")["ok"]
    deadline = time.monotonic() + 30
    while rig.loop.sup.mode != Mode.RUNNING and time.monotonic() < deadline:
        time.sleep(0.01)
    assert rig.loop.sup.mode == Mode.RUNNING
    return rig


def install(rig, text: str) -> dict:
    """Through the daemon's control socket, as `rtctl gains install` sends it."""
    return control.call(rig.daemon.socket_path,
                        {"cmd": "gains_install", "file": text, "name": "test.json"}, timeout=120)


def paper_doc() -> dict:
    return json.loads(PAPER_GAINS.read_text())


def resealed(doc: dict) -> str:
    doc["sha256"] = gains.canonical_hash(doc)
    return json.dumps(doc)


def bad_files():
    wrong_shape = paper_doc()
    wrong_shape["K"] = [[1.0, 2.0, 3.0]]
    nan = PAPER_GAINS.read_text().replace("4.78", "NaN", 1)
    failing = paper_doc()
    failing["K"][0][2] = 8.0  # a gain the published certificate does not prove
    return {
        "wrong shape": (resealed(wrong_shape), "shape"),
        "NaN": (nan, "NaN is not a number"),
        "failing certificate": (resealed(failing), "(10) vertex"),
        "not JSON": ("{", "not valid JSON"),
    }


@pytest.mark.parametrize("case", list(bad_files()))
def test_bad_gain_file_is_refused_and_changes_nothing(rig_factory, case):
    text, words = bad_files()[case]
    rig = running_rig(rig_factory)
    before = (rig.loop.gains, rig.daemon.store.versions(), rig.daemon.store.current().version)
    reply = install(rig, text)
    assert not reply["ok"] and words in reply["error"] + reply.get("report", "")
    assert (rig.loop.gains, rig.daemon.store.versions(),
            rig.daemon.store.current().version) == before
    assert rig.loop.sup.mode == Mode.RUNNING


def test_paper_gain_is_refused_by_a_500_Hz_daemon(rig_factory, our_fd_gains, our_gains):
    rig = running_rig(rig_factory, our_fd_gains, control={"rate_hz": 500.0})
    before = rig.loop.gains
    reply = install(rig, PAPER_GAINS.read_text())
    assert not reply["ok"]
    assert "discrete loop at 500 Hz" in reply["error"]
    assert rig.loop.gains is before
    # An observer designed for 1 kHz is refused by a 500 Hz loop, whatever its K.
    reply = install(rig, our_gains.read_text())
    assert not reply["ok"] and "observer designed for 500 Hz" in reply["error"], reply
    assert rig.loop.gains is before


def test_good_gain_swaps_while_running_without_a_missed_cycle(rig_factory, our_gains):
    rig = running_rig(rig_factory)
    assert isinstance(rig.loop.update.estimator, Estimator)  # K*: finite differences
    reply = install(rig, our_gains.read_text())
    assert reply["ok"], reply
    assert isinstance(rig.loop.update.estimator, Observer)  # ours: its observer, seeded
    swap_cycle = reply["cycle"]
    time.sleep(0.3)
    rig.stop.set()
    records = rig.collect()
    versions = records["gains_version"]
    assert set(versions) == {1, 2}
    i = int(np.argmax(versions == 2))
    assert records["seq"][i] - 1 == swap_cycle  # the first cycle after the boundary
    window = records[i - 500:i + 500]
    assert (np.diff(window["seq"]) == 1).all()  # no cycle skipped
    assert (window["flags"] & 7 == 0).all()  # nothing late or missing around it
    assert (window["mode"] == Mode.RUNNING).all()
    assert rig.loop.stats.late == 0
    # And back: rollback re-verifies and swaps to the previous version.
    rig._thread.join(timeout=10)
    rig.stop.clear()
    rig.run_async()
    back = control.call(rig.daemon.socket_path, {"cmd": "gains_rollback"}, timeout=120)
    assert back["ok"] and back["version"] == 1, back
    assert rig.loop.gains.version == 1 and rig.daemon.store.current().version == 1
    assert isinstance(rig.loop.update.estimator, Estimator)


@pytest.fixture(scope="module")
def little_room_gains(tmp_path_factory):
    """K for a 3 N*m torque limit: less room for an excitation than K* leaves."""
    from rtctl.apps.cli import main
    path = tmp_path_factory.mktemp("gains") / "K-3Nm.json"
    assert main(["gains", "synth", "--torque-limit", "3", "--estimator", "finite_difference",
                 "-o", str(path)]) == 0
    return path


def test_a_swap_to_gains_with_less_room_stops_the_running_excitation(rig_factory,
                                                                      little_room_gains):
    # Upright and still: nothing but the swap ends the excitation.
    rig = running_rig(rig_factory, sim={"platform_scale": 0.0}, x0=(0.0, 0.0, 0.0, 0.0))
    room = rig.daemon.excitations.allowance_Nm(rig.daemon.loop.gains)
    started = rig.daemon.requests.handle({"cmd": "excite", "seconds": 600.0, "amplitude_Nm": room,
                                 "cart_speed_mps": 0.0, "deadline_s": time.monotonic() + 60})
    assert started["ok"], started
    reply = install(rig, little_room_gains.read_text())
    assert reply["ok"], reply
    smaller = rig.daemon.excitations.allowance_Nm(rig.daemon.loop.gains)  # now the new gain's
    assert smaller < room, (smaller, room)
    e = rig.loop.update.excitation
    assert not e.active and e.ended == (
        f"the gains changed to {rig.loop.gains.id}, which allow +/-{smaller:.4f} N*m, not its "
        f"+/-{room:.4f} N*m")
    assert any(ev.startswith("excitation stopped: the gains changed") for ev in rig.daemon.events)
    # And no torque of it after the swap.
    time.sleep(0.3)
    rig.stop.set()
    records = rig.collect()
    after = records[records["gains_version"] == 2]
    assert len(after) > 100 and (after["excitation_Nm"] == 0.0).all()


def test_a_swap_stops_an_excitation_with_a_cart_reference(rig_factory, little_room_gains):
    # Its torque, -K x_r, and its bound are the replaced gains': any swap ends it.
    rig = running_rig(rig_factory, sim={"platform_scale": 0.0}, x0=(0.0, 0.0, 0.0, 0.0))
    started = rig.daemon.requests.handle({"cmd": "excite", "seconds": 600.0, "amplitude_Nm": 0.0,
                                          "cart_amplitude_m": 0.01, "cart_speed_mps": 0.02,
                                          "deadline_s": time.monotonic() + 60})
    assert started["ok"] and "cart reference" in started["message"], started
    reply = install(rig, little_room_gains.read_text())
    assert reply["ok"], reply
    e = rig.loop.update.excitation
    assert not e.active and e.ended == (
        f"the gains changed to {rig.loop.gains.id}: the cart reference's torque and bound were "
        "those of the gains it replaced")
    time.sleep(0.3)
    rig.stop.set()
    records = rig.collect()
    after = records[records["gains_version"] == 2]
    assert len(after) > 100 and (after["excitation_Nm"] == 0.0).all()


def rtctl(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "rtctl.apps.cli", *args], capture_output=True,
                          text=True, cwd=ROOT, timeout=120)


def test_cli_on_the_control_socket(rig_factory, our_gains, tmp_path):
    rig = rig_factory()
    rig.run_async()
    sock = str(rig.daemon.socket_path)
    st = rtctl("status", "--socket", sock)
    assert st.returncode == 0 and "mode IDLE" in st.stdout and "paper-K-star" in st.stdout
    assert rtctl("arm", "--socket", sock).returncode == 0
    time.sleep(0.5)
    st = json.loads(rtctl("status", "--socket", sock, "--json").stdout)
    assert st["mode"] == "RUNNING"
    assert st["loop"]["cycles"] > 100 and "p99" in st["loop"]["compute_us"]
    # The loop thread answers with plain values; the percentiles are the server's work.
    assert "loop" not in rig.loop.request("status")
    again = rtctl("arm", "--socket", sock)
    assert again.returncode == 1 and "cannot arm in RUNNING" in again.stderr
    assert rtctl("reset", "--socket", sock).returncode == 1  # no fault to reset
    inst = rtctl("gains", "install", str(our_gains), "--socket", sock)
    assert inst.returncode == 0, inst.stderr
    assert "installed as version 2" in inst.stdout
    listing = rtctl("gains", "list", "--socket", sock).stdout
    assert "* " in listing and "0002-synthesized" in listing
    rb = rtctl("gains", "rollback", "--socket", sock)
    assert rb.returncode == 0 and "version 1" in rb.stdout
    assert rtctl("stop", "--socket", sock).returncode == 0
    # Judged on the transition, not the mode some wall time later: in lockstep, seconds of
    # plant pass in that time, the stick falls and the cart may close a limit switch (EMCY).
    modes = [e for e in rig.daemon.events if e.startswith("mode ")]
    assert modes[:2] == ["mode ARMED -> RUNNING", "mode STOPPING -> IDLE"], modes
    gone = rtctl("status", "--socket", str(tmp_path / "none.sock"))
    assert gone.returncode == ExitStatus.NO_DAEMON and "no rtctl daemon at" in gone.stderr


def test_offline_install_writes_the_store(tmp_path, our_gains):
    r = rtctl("gains", "install", "--offline", str(our_gains), "--state-dir", str(tmp_path))
    assert r.returncode == 0, r.stderr
    assert "version 1" in r.stdout
    assert (tmp_path / "gains" / "current").is_symlink()
    bad = tmp_path / "bad.json"
    doc = paper_doc()
    doc["K"][0][2] = 8.0
    bad.write_text(resealed(doc))
    r = rtctl("gains", "install", "--offline", str(bad), "--state-dir", str(tmp_path))
    assert r.returncode == 1 and "store is unchanged" in r.stderr
    assert sorted(p.name[:4] for p in (tmp_path / "gains").glob("0*.json")) == ["0001"]
