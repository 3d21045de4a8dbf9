"""The supervisor's timing interlocks follow the running gains' timing certificate
(DESIGN.md §5): left out of the config, they are the certificate's; set stricter, the
config's; set looser, refused at start-up and at an install unless waived."""

from __future__ import annotations

import dataclasses

import pytest

from rtctl.design import gains
from rtctl.runtime import control
from rtctl.runtime.supervisor import TimingLimitsError

from ..conftest import PAPER_GAINS

CERTIFIED = {"stale_cycles": 9, "overrun_streak": 10}  # K*'s: 8 lost, 8-period stalls


@pytest.fixture
def untimed(tmp_path):
    """K* without its timing certificate (resealed)."""
    path = tmp_path / "untimed.json"
    gain = dataclasses.replace(gains.load(PAPER_GAINS), timing=None, name="paper-untimed")
    gains.save(gain, path)
    return path


def limits(rig) -> dict[str, int]:
    return {"stale_cycles": rig.loop.sup.stale_cycles,
            "overrun_streak": rig.loop.sup.overrun_streak}


def test_left_out_they_are_the_certificate_s(rig_factory):
    assert limits(rig_factory()) == CERTIFIED


def test_set_stricter_they_are_the_config_s(rig_factory):
    rig = rig_factory(supervisor={"stale_cycles": 2, "overrun_streak": 4})
    assert limits(rig) == {"stale_cycles": 2, "overrun_streak": 4}


def test_without_a_certificate_they_are_the_config_s_defaults(rig_factory, untimed):
    assert limits(rig_factory(gains=untimed)) == {"stale_cycles": 3, "overrun_streak": 5}


def test_set_looser_the_start_is_refused_naming_both_numbers(rig_factory):
    with pytest.raises(TimingLimitsError) as err:
        rig_factory(supervisor={"overrun_streak": 50})
    text = str(err.value)
    assert "[supervisor] overrun_streak = 50 is looser than 10" in text, text
    assert "waive_timing_certificate = true" in text


def test_set_looser_and_waived_it_runs_with_a_warning(rig_factory, caplog):
    rig = rig_factory(supervisor={"overrun_streak": 50, "waive_timing_certificate": True})
    assert limits(rig) == {"stale_cycles": 9, "overrun_streak": 50}
    assert any("timing interlocks not certified" in r.getMessage() for r in caplog.records)


@pytest.mark.slow
def test_an_install_changes_the_limits_with_the_gains_or_is_refused(rig_factory, untimed):
    # The config's 50 is allowed while the gains have no certificate, and refuses K*'s.
    rig = rig_factory(gains=untimed, supervisor={"overrun_streak": 50})
    rig.run_async()
    sock = rig.daemon.socket_path
    reply = control.call(sock, {"cmd": "gains_install", "file": PAPER_GAINS.read_text()},
                         timeout=120)
    assert not reply["ok"] and "overrun_streak = 50 is looser than 10" in reply["error"], reply
    assert rig.loop.gains.id.startswith("paper-untimed")
    assert rig.daemon.store.current().gain.name == "paper-untimed"
    assert rig.loop.sup.overrun_streak == 50
    rig.stop.set()
    rig._thread.join(timeout=10)
    rig.close()
    # Left to the gains: swapping in K* takes its limits at the same cycle boundary.
    rig = rig_factory(gains=untimed)
    rig.run_async()
    reply = control.call(rig.daemon.socket_path,
                         {"cmd": "gains_install", "file": PAPER_GAINS.read_text()}, timeout=120)
    assert reply["ok"], reply
    assert limits(rig) == CERTIFIED
    assert any("from the timing certificate of paper-K-star" in e for e in rig.daemon.events)
