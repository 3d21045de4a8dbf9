"""`rtctl gains synth` and `rtctl gains verify` as a user runs them, in a subprocess."""

from __future__ import annotations

import json
import shlex
import subprocess
import sys

import pytest

from rtctl.errors import ExitStatus

from ..conftest import PAPER_GAINS, ROOT

pytest.importorskip("rtctl.design.synth")


def rtctl(*args: str, cwd=None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "rtctl.apps.cli", *args], capture_output=True,
                          text=True, cwd=cwd or ROOT, timeout=120)


def test_synth_then_verify(tmp_path):
    out = tmp_path / "K.json"
    r = rtctl("gains", "synth", "-o", str(out))
    assert r.returncode == 0, r.stderr
    assert "synthesis time" in r.stdout and "problem (33)" in r.stdout
    doc = json.loads(out.read_text())
    assert doc["schema"] == "rtctl.gains/1" and doc["checks"]["passed"] is True
    assert doc["checks"]["rates_hz"] == [1000.0]
    assert doc["estimator"]["kind"] == "observer" and doc["checks"]["estimator"] == "observer"
    v = rtctl("gains", "verify", str(out))
    assert v.returncode == 0, v.stdout + v.stderr
    assert "VERIFIED" in v.stdout and "estimator: observer (steady-state Kalman) at 1000 Hz" \
        in v.stdout
    # With finite differences this K is safe from 393 Hz; with its observer from 158 Hz.
    assert "minimum safe loop rate: 158 Hz (the observer redesigned for each rate)" in v.stdout
    assert "disturbance margin: alpha = 1.27" in v.stdout
    assert "sampled loop at 1000 Hz with its estimator" in v.stdout


def test_synth_with_the_papers_finite_differences(tmp_path):
    out = tmp_path / "K.json"
    r = rtctl("gains", "synth", "--estimator", "finite_difference", "-o", str(out))
    assert r.returncode == 0, r.stderr
    v = rtctl("gains", "verify", str(out), "--no-margin")
    assert "estimator: finite differences (the paper's)" in v.stdout
    assert "minimum safe loop rate: 393 Hz" in v.stdout


def test_verify_says_a_file_without_an_estimator_runs_the_configs():
    v = rtctl("gains", "verify", str(PAPER_GAINS), "--no-margin")
    assert "estimator: finite differences (the paper's) (from the config: the file names " \
           "none)" in v.stdout


def test_verify_refuses_the_paper_gain_at_500_Hz():
    r = rtctl("gains", "verify", str(PAPER_GAINS), "--rate", "500", "--no-margin")
    assert r.returncode == ExitStatus.FAILED
    assert "FAIL  discrete loop at 500 Hz, vertex 1" in r.stdout
    assert "NOT VERIFIED" in r.stdout
    assert "minimum safe loop rate: 564 Hz" in r.stdout


@pytest.mark.slow
def test_verify_at_another_rate_names_the_command_whose_file_passes_there(tmp_path):
    """A synthesized K is safe from 158 Hz with its observer redesigned, but the file's
    observer is for 1 kHz: refused at 500 Hz as stored (the daemon runs it as stored), with
    the command that writes a file for 500 Hz, which then passes at 500 Hz."""
    K = tmp_path / "K.json"
    assert rtctl("gains", "synth", "-o", str(K), cwd=tmp_path).returncode == 0
    v = rtctl("gains", "verify", str(K), "--rate", "500", "--no-margin", cwd=tmp_path)
    assert v.returncode == ExitStatus.FAILED, v.stdout + v.stderr
    assert "minimum safe loop rate: 158 Hz" in v.stdout
    assert "FAIL  observer designed for 500 Hz" in v.stdout
    command = f"rtctl gains estimator {K} --rate 500 -o {tmp_path / 'K-500hz.json'}"
    assert v.stdout.rstrip().splitlines()[-1].endswith(f"certified: {command}"), v.stdout
    e = rtctl(*shlex.split(command)[1:], cwd=tmp_path)
    assert e.returncode == 0, e.stdout + e.stderr
    v = rtctl("gains", "verify", str(tmp_path / "K-500hz.json"), "--rate", "500", "--no-margin",
              cwd=tmp_path)
    assert v.returncode == 0, v.stdout + v.stderr
    assert "estimator: observer (steady-state Kalman) at 500 Hz" in v.stdout
    assert "VERIFIED" in v.stdout and "gains estimator" not in v.stdout


def test_verify_bare_K_searches_a_certificate(tmp_path):
    bare = tmp_path / "bare.json"
    bare.write_text('{"K": [[4.78, 11.38, 21.39, 4.44]]}')
    r = rtctl("gains", "verify", str(bare), "--no-margin")
    assert r.returncode == 0, r.stdout + r.stderr
    assert "searched one for this fixed K" in r.stdout


def test_verify_bad_file_is_one_clear_line(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text('{"K": [[1, 2, 3]]}')
    r = rtctl("gains", "verify", str(bad))
    assert r.returncode == ExitStatus.BAD_INPUT
    assert r.stderr.strip().startswith("rtctl:") and "shape (1, 3)" in r.stderr
    assert "Traceback" not in r.stderr


def test_bad_config_is_named(tmp_path):
    cfg = tmp_path / "rig.toml"
    cfg.write_text("[plant]\ncart_mass_kg = -1\n")
    r = rtctl("gains", "verify", str(PAPER_GAINS), "--config", str(cfg))
    assert r.returncode == ExitStatus.BAD_INPUT, r.stderr
    assert "[plant] cart_mass_kg must be > 0 kg, got -1" in r.stderr
    cfg.write_text("[plant]\ncart_mass = 5\n")
    r = rtctl("gains", "verify", str(PAPER_GAINS), "--config", str(cfg))
    assert r.returncode == ExitStatus.BAD_INPUT and "unknown key(s) ['cart_mass']" in r.stderr


def test_synth_with_torque_limit_and_free_disturbance(tmp_path):
    r = rtctl("gains", "synth", "--torque-limit", "3", "-o", str(tmp_path / "K3.json"))
    assert r.returncode == 0, r.stderr
    v = rtctl("gains", "verify", str(tmp_path / "K3.json"), "--torque-limit", "3", "--no-margin")
    assert "torque limit 3 N*m: within" in v.stdout
    r = rtctl("gains", "synth", "--free-disturbance", "-o", str(tmp_path / "K15.json"))
    assert r.returncode == 0, r.stderr
    assert "problem (15)" in r.stdout


def test_python_m_rtctl_is_the_rtctl_command():
    r = subprocess.run([sys.executable, "-m", "rtctl", "gains", "verify", str(PAPER_GAINS),
                        "--no-margin"], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert r.returncode == 0 and "VERIFIED" in r.stdout, r.stderr


def test_plot_without_matplotlib_says_how_to_get_it(tmp_path):
    """The daemon's install leaves matplotlib out; `rtctl plot` then says what to install."""
    code = ("import sys; sys.modules['matplotlib'] = None; from rtctl.apps.cli import main; "
            f"sys.exit(main(['plot', {str(tmp_path / 'run.mcap')!r}]))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT,
                       timeout=120)
    assert r.returncode == ExitStatus.UNAVAILABLE, r.stderr
    assert "pip install 'rtctl[plot]'" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr


@pytest.mark.slow
def test_gains_timing_reproduces_the_shipped_certificate_and_verify_prints_it(tmp_path):
    """`rtctl gains timing` on K* with finite differences finds what the shipped file
    stores; `verify` re-checks it and prints the tolerance and the supervisor's limits; a
    file given another estimator loses it (it was certified with the old one)."""
    out = tmp_path / "K-timed.json"
    r = rtctl("gains", "timing", str(PAPER_GAINS), "-o", str(out))
    assert r.returncode == 0, r.stdout + r.stderr
    stored = json.loads(PAPER_GAINS.read_text())["timing"]
    found = json.loads(out.read_text())["timing"]
    for key in ("rate_hz", "max_stall_periods", "max_lost_replies", "min_spacing_cycles"):
        assert found[key] == stored[key], key
    assert "stale_cycles 9, overrun_streak 10" in r.stdout, r.stdout
    v = rtctl("gains", "verify", str(out), "--no-margin", "--no-min-rate")
    assert v.returncode == 0, v.stdout + v.stderr
    assert ("timing faults: master stalls up to 8 period(s) and up to 8 lost replies in a "
            "row, each at least 9 cycle(s) after the last (at 1000 Hz)") in v.stdout, v.stdout
    v = rtctl("gains", "verify", str(out), "--rate", "2000", "--no-margin", "--no-min-rate")
    assert "timing faults: not certified at 2000 Hz" in v.stdout, v.stdout
    e = rtctl("gains", "estimator", str(out), "--estimator", "filtered", "-o",
              str(tmp_path / "K-filtered.json"))
    assert e.returncode == 0, e.stdout + e.stderr
    assert "timing" not in json.loads((tmp_path / "K-filtered.json").read_text())
