"""`rtctl identify`: the simulated rig made other than [plant] says, identified from the
daemon's recordings, designed for over its intervals, and balanced (lockstep)."""

import re
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from rtctl.apps.demo import balance
from rtctl.apps.identify import FAULT_LEAD_S, load_recordings
from rtctl.apps.round_trip import ROUND_TRIP_CONFIG, SETTLE_S
from rtctl.config import load_config
from rtctl.lockstep import MasterStall
from rtctl.sim.simulator import true_plant


def rtctl(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "rtctl.apps.cli", *args], cwd=cwd,
                          capture_output=True, text=True, timeout=900, stdin=subprocess.DEVNULL)


def test_the_round_trip_identifies_the_plant_and_its_gains_balance_it(tmp_path):
    r = rtctl("identify", "--round-trip", "--out-dir", str(tmp_path), cwd=tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    out = r.stdout
    truth = true_plant(load_config(ROUND_TRIP_CONFIG))
    # What the simulator was made: cart +10 %, stick -10 %, twice the deadzone, viscous.
    assert truth.cart_mass_kg == pytest.approx(5.73 * 1.1)
    assert truth.stick_mass_kg == pytest.approx(0.48 * 0.9)
    assert truth.deadzone_Nm == pytest.approx(2 * 0.0228)
    assert truth.viscous_friction_N_per_mps == 8.0
    cfg = tomllib.loads((tmp_path / "identified.toml").read_text())
    plant, intervals = cfg["plant"], cfg["plant_intervals"]
    for name, within in (("cart_mass_kg", 0.05), ("stick_mass_kg", 0.05),
                         ("stick_half_length_m", 0.05), ("ballscrew_efficiency", 0.05),
                         ("deadzone_Nm", 0.2), ("viscous_friction_N_per_mps", 0.2)):
        true = getattr(truth, name)
        assert abs(plant[name] - true) <= within * true, (name, plant[name], true)
        if name in intervals:
            low, high = intervals[name]
            assert low <= true <= high, (name, intervals[name], true)
    assert "ballscrew_efficiency" not in intervals  # held: only m/eta is identifiable
    # The loop inverts the identified deadzone; the design covers what its interval leaves.
    low, high = intervals["deadzone_Nm"]
    assert low <= cfg["control"]["deadzone_compensation_Nm"] <= high
    band = re.search(r"actuator band \+/-([0-9.e-]+) N\*m \(the deadzone less \[control\] "
                     r"deadzone_compensation_Nm", out)
    assert band and float(band[1]) < 0.2 * truth.deadzone_Nm, out
    assert "polytope: 32 vertices" in out and "VERIFIED" in out, out
    assert out.rstrip().endswith("round trip: BALANCED"), out
    assert (tmp_path / "identified.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # The config it wrote is one `rtctl gains synth` and the daemon read.
    assert load_config(tmp_path / "identified.toml").plant_intervals.given()


def record(tmp_path: Path, seconds: float, **sim) -> Path:
    run = balance(seconds, None, quiet=True, silent=True, config=ROUND_TRIP_CONFIG,
                  record_dir=tmp_path / "rec", sim_changes=sim)
    assert run.balanced and run.recording
    return Path(run.recording)


def test_a_recording_too_short_says_so_and_writes_nothing(tmp_path):
    mcap = record(tmp_path, 3.0)
    r = rtctl("identify", str(mcap), "--config", str(ROUND_TRIP_CONFIG), cwd=tmp_path)
    assert r.returncode == 1, r.stdout + r.stderr
    held = re.search(r"too short: the recordings hold (\d+\.\d\d) s of balancing", r.stdout)
    assert held and 2.5 < float(held[1]) < 3.5, r.stdout  # the 3 s run, as the loop stopped
    assert "at least 5 s" in r.stdout
    assert "nothing written" in r.stdout
    assert not (tmp_path / "identified.toml").exists()


def test_a_recording_without_excitation_says_what_is_missing(tmp_path):
    # Upright and still, the platform still: the loop has almost nothing to do.
    mcap = record(tmp_path, 8.0, x0=(0.0, 0.0, 0.0, 0.0))
    r = rtctl("identify", str(mcap), "--config", str(ROUND_TRIP_CONFIG), cwd=tmp_path)
    assert r.returncode == 1, r.stdout + r.stderr
    assert "do not determine" in r.stdout and "rtctl identify --excite" in r.stdout, r.stdout
    assert "interval" not in r.stdout  # no numbers offered as if they were estimates
    assert not (tmp_path / "identified.toml").exists()


@pytest.mark.slow
def test_without_matplotlib_the_png_is_skipped_once_and_the_config_written(tmp_path):
    run = balance(SETTLE_S + 8.0 + 0.5, None, quiet=True, silent=True, config=ROUND_TRIP_CONFIG,
                  record_dir=tmp_path / "rec", excite={"seconds": 8.0, "delay_s": SETTLE_S})
    assert run.balanced and run.recording
    # A None in sys.modules makes `import matplotlib` raise ImportError, as if not installed.
    code = ("import sys\n"
            "sys.modules['matplotlib'] = None\n"
            "from rtctl.apps.cli import main\n"
            "sys.exit(main(sys.argv[1:]))\n")
    r = subprocess.run([sys.executable, "-c", code, "identify", run.recording, "--config",
                        str(ROUND_TRIP_CONFIG)], cwd=tmp_path, capture_output=True, text=True,
                       timeout=900, stdin=subprocess.DEVNULL)
    assert r.returncode == 0, r.stdout + r.stderr
    skipped = [line for line in r.stdout.splitlines() if "matplotlib" in line]
    assert skipped == ["skipped identified.png: the plot needs matplotlib: pip install "
                       "'rtctl[plot]'"], r.stdout + r.stderr
    assert load_config(tmp_path / "identified.toml").plant_intervals.given()
    assert not (tmp_path / "identified.png").exists()


def test_a_run_that_tripped_is_refused_naming_the_trip_not_too_little_excitation(tmp_path):
    # The stick's encoder counting the other way: the loop pushes the stick over and trips.
    run = balance(8.0, None, quiet=True, silent=True, config=ROUND_TRIP_CONFIG,
                  record_dir=tmp_path / "rec", sim_changes={"stick_sign_flipped": True})
    assert run.faults and run.recording, run.faults
    r = rtctl("identify", run.recording, "--config", str(ROUND_TRIP_CONFIG), cwd=tmp_path)
    assert r.returncode == 1, r.stdout + r.stderr
    tripped = re.search(r"The runs tripped: ([A-Z_]+) at cycle \d+ of sim-identify-\S+\.mcap "
                        r"\(the 0\.2 s before each trip", r.stdout)
    assert tripped and tripped[1] in " ".join(run.faults), (r.stdout, run.faults)
    assert "too little excitation" not in r.stdout, r.stdout
    assert not (tmp_path / "identified.toml").exists()


def test_the_motion_before_a_trip_is_left_out_of_what_is_fitted(tmp_path):
    # A master stall of 50 periods at 3 s, past what the gains' timing certificate allows
    # (8): OVERRUN trips the balanced run there.
    run = balance(6.0, None, quiet=True, silent=True, config=ROUND_TRIP_CONFIG,
                  record_dir=tmp_path / "rec", timing=[MasterStall(3.0, 50)])
    assert run.faults and "OVERRUN" in run.faults[0], run.faults
    rate = load_config(ROUND_TRIP_CONFIG).control.rate_hz
    recorded = load_recordings([Path(run.recording)], rate)
    (fault,) = recorded.faults
    at = int(re.match(r"OVERRUN at cycle (\d+) of ", fault)[1])
    (seg,) = recorded.segments
    # The stretch from the arm to the trip, less FAULT_LEAD_S: it ends that long before it.
    whole = at - 1 - seg.cycles
    assert abs(whole - FAULT_LEAD_S * rate) <= 30, (at, seg.cycles)  # the arm: 12 cycles here
