"""Certification that cannot be talked into passing: rounding claims held to the digits the
numbers have and to each check's own scale, and the torque limit as a failing check."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from rtctl.config import load_config
from rtctl.design import certify, gains
from rtctl.design.plant import polytope
from rtctl.design.workflow import judge
from rtctl.runtime import control
from rtctl.sim.service import SIM_CONFIG
from rtctl.vocabulary import Mode

from ..conftest import PAPER_GAINS

TOL = 1e-7  # the configs' lmi_margin / 10
DEGENERATE_P = [[1000, 0, 0, 0], [0, 1e-6, 0, 0], [0, 0, 1e-6, 0], [0, 0, 0, 1e-6]]


def paper_doc() -> dict:
    return json.loads(PAPER_GAINS.read_text())


def sealed(doc: dict) -> str:
    doc["sha256"] = gains.canonical_hash(doc)
    return json.dumps(doc)


def degenerate(rounding: dict) -> str:
    """The reproduction: the paper's K with P = diag(1000, 1e-6, 1e-6, 1e-6)."""
    doc = paper_doc()
    doc["certificate"]["P"] = DEGENERATE_P
    doc["certificate"]["rounding"] = rounding
    return sealed(doc)


def test_rounding_claim_of_1e10_is_refused_naming_the_claim():
    with pytest.raises(gains.GainFileError) as err:
        gains.parse(degenerate({"K": 1e10, "P": 1e10, "tau_inv": 1e10, "eps": 1e10}), "x.json")
    assert err.value.field.startswith("certificate.rounding.")
    assert "claims rounding the values do not have" in str(err.value)


@pytest.mark.parametrize(("key", "claim", "digits"), [
    ("K", 0.05, "0.005"), ("P", 0.5, "0.005"), ("tau_inv", 0.5, "0.05"), ("eps", 5e-4, "0.00005"),
])
def test_rounding_claim_coarser_than_the_printed_digits_is_refused(key, claim, digits):
    doc = paper_doc()
    doc["certificate"]["rounding"][key] = claim
    with pytest.raises(gains.GainFileError) as err:
        gains.parse(sealed(doc), "x.json")
    assert err.value.field == f"certificate.rounding.{key}"
    assert f"printed to digits of half-unit {digits}" in str(err.value)


def test_degenerate_P_with_its_honest_rounding_is_not_verified(model):
    """Even claiming only what 1e-6 is printed to, the certificate is refuted, torque too."""
    g = gains.parse(degenerate({"K": 0.005, "P": 5e-7, "tau_inv": 0.05, "eps": 5e-5}))
    j = judge(model, g, 1000.0, 8.0, TOL, with_margin=False)
    failed = {c.name for c in j.report.failed()}
    assert not j.report.passed
    assert "(10) vertex 1 corner 1" in failed
    assert "max |tau| on the certified set <= 8 N*m" in failed
    assert j.report.saturation_Nm[0] == pytest.approx(24632.3, abs=0.1)


def test_rounding_allowance_is_bounded_by_each_checks_scale(model, paper_gain):
    """P* printed to 1 decimal claims an honest 0.05: its first-order allowance would be ~10x
    the paper's, the scale bound holds it to 1e-6 of ||M||, and the certificate is refuted."""
    doc = paper_doc()
    doc["certificate"]["P"] = np.round(paper_gain.cert.P, 1).tolist()
    doc["certificate"]["rounding"]["P"] = 0.05
    g = gains.parse(sealed(doc))
    checks = {c.name: c for c in certify.certificate_checks(model, g.K, g.cert, TOL, g.rounding)}
    Q = np.linalg.inv(g.cert.P)
    for j in range(model.q):
        for l_, w in enumerate(certify.disturbance_corners(model.w_upper, model.w_lower), 1):
            M = certify.lmi10_matrix(model.A[j], model.Bu[j], model.Bw[j], Q, g.K @ Q, w,
                                     g.cert.tau_inv, g.cert.eps)
            bound = 1e-6 * np.max(np.abs(np.linalg.eigvalsh(M)))
            assert checks[f"(10) vertex {j + 1} corner {l_}"].slack == pytest.approx(bound)
    assert not judge(model, g, 1000.0, 8.0, TOL, with_margin=False).report.passed


def test_torque_above_the_limit_on_the_certified_set_is_a_failing_check(model, paper_gain):
    at_7 = judge(model, paper_gain, 1000.0, 7.0, TOL, with_margin=False).report
    assert [c.name for c in at_7.failed()] == ["max |tau| on the certified set <= 7 N*m"]
    assert at_7.failed()[0].margin == pytest.approx(7.0 - 7.166, abs=1e-3)


@pytest.mark.parametrize("config", [None, SIM_CONFIG], ids=["rig.toml", "sim.toml"])
def test_paper_K_star_verifies_at_1_kHz_and_not_at_500_Hz_with_the_default_configs(
        config, paper_gain):
    cfg = load_config(config)
    model = polytope(cfg.plant, cfg.platform)
    limit = cfg.control.torque_limit_Nm
    ok = judge(model, paper_gain, cfg.control.rate_hz, limit, TOL, with_margin=False).report
    assert cfg.control.rate_hz == 1000.0 and ok.passed, [c.name for c in ok.failed()]
    assert ok.saturation_Nm[0] == pytest.approx(7.166, abs=1e-3) and limit == 8.0
    assert round(ok.min_stable_rate_hz) == 564
    slow = judge(model, paper_gain, 500.0, limit, TOL, with_margin=False).report
    assert {c.name for c in slow.failed()} == {f"discrete loop at 500 Hz, vertex {j}"
                                               for j in (1, 2)}


@pytest.mark.parametrize("config", [None, SIM_CONFIG], ids=["rig.toml", "sim.toml"])
def test_synthesized_gain_passes_with_the_default_configs(config, ours):
    cfg = load_config(config)
    model = polytope(cfg.plant, cfg.platform)
    r = certify.verify(model, ours.K, ours.cert, cfg.control.rate_hz, cfg.control.torque_limit_Nm,
                       TOL)
    assert r.passed, [c.name for c in r.failed()]
    assert r.saturation_Nm[0] < cfg.control.torque_limit_Nm


def test_overflowing_certificate_is_a_refusal_not_a_warning(model, paper_gain, recwarn):
    tiny = certify.Certificate(np.eye(4) * 1e-306, 0.2, 0.0075, 20.0)
    with pytest.raises(certify.NumericalRangeError, match="out of any usable range"):
        certify.verify(model, paper_gain.K, tiny, 1000.0, 8.0)
    assert not [w for w in recwarn if issubclass(w.category, RuntimeWarning)]


def _swapped_state() -> str:
    doc = paper_doc()
    doc["state"][2], doc["state"][3] = doc["state"][3], doc["state"][2]
    return sealed(doc)


def test_running_daemon_refuses_hostile_texts_and_keeps_its_gains(rig_factory):
    """Through the control socket, as `rtctl gains install` sends a file's text."""
    rig = rig_factory()
    rig.run_async()
    assert rig.loop.request("arm")["ok"]
    deadline = time.monotonic() + 30
    while rig.loop.sup.mode != Mode.RUNNING:
        assert time.monotonic() < deadline, f"not RUNNING after 30 s: {rig.loop.sup.mode}"
        time.sleep(0.01)
    before = (rig.loop.gains, rig.daemon.store.versions(), rig.daemon.store.current().version)
    texts = {
        "certificate.rounding.K: half-unit 1e+10 claims rounding":
            degenerate({"K": 1e10, "P": 1e10, "tau_inv": 1e10, "eps": 1e10}),
        "json: nested deeper than 16 levels": '{"K": ' + "[" * 20_000 + "]" * 20_000 + "}",
        "K[0][0]: an integer of 400 digits": PAPER_GAINS.read_text().replace("4.78", "9" * 400),
        "state[2]: name 'thetadot', expected 'theta'": _swapped_state(),
    }
    for words, text in texts.items():
        reply = control.call(rig.daemon.socket_path, {
            "cmd": "gains_install", "name": "hostile.json", "file": text}, timeout=120)
        assert not reply["ok"] and f"hostile.json: {words}" in reply["error"], reply
        assert (rig.loop.gains, rig.daemon.store.versions(),
                rig.daemon.store.current().version) == before
        assert rig.loop.sup.mode == Mode.RUNNING
