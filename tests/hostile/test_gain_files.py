"""Hostile gain files and texts: each refused with a GainFileError that names what and where,
before anything is computed from it; and hypothesis over mutations of the paper's document."""

from __future__ import annotations

import copy
import json
import math
import os
import subprocess
import sys
from decimal import Decimal

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rtctl.design import certify, gains
from rtctl.design.workflow import judge
from rtctl.errors import RtctlError

from ..conftest import PAPER_GAINS, ROOT

PAPER = json.loads(PAPER_GAINS.read_text())
TOL = 1e-7


def paper_doc() -> dict:
    return copy.deepcopy(PAPER)


def sealed(doc: dict) -> str:
    doc["sha256"] = gains.canonical_hash(doc)
    return json.dumps(doc)


def refusal(text: str) -> gains.GainFileError:
    with pytest.raises(gains.GainFileError) as err:
        gains.parse(text, "bad.json")
    assert str(err.value).startswith(f"bad.json: {err.value.field}: ")
    return err.value


def test_theta_and_thetadot_swapped_is_refused_naming_the_entry():
    doc = paper_doc()
    doc["state"][2], doc["state"][3] = doc["state"][3], doc["state"][2]
    err = refusal(sealed(doc))
    assert str(err) == "bad.json: state[2]: name 'thetadot', expected 'theta'"


def test_x_c_in_mm_is_refused_naming_the_unit():
    doc = paper_doc()
    doc["state"][0]["unit"] = "mm"
    assert str(refusal(sealed(doc))) == "bad.json: state[0]: unit 'mm' of 'x_c', expected 'm'"


@pytest.mark.parametrize(("edit", "field", "words"), [
    (lambda d: d["input"][0].update(unit="N.m"), "input[0]", "unit 'N.m' of 'tau'"),
    (lambda d: d["input"][0].update(name="torque"), "input[0]", "name 'torque', expected 'tau'"),
    (lambda d: d["state"].pop(), "state", "3 entries, expected 4"),
    (lambda d: d.pop("state"), "state", "missing"),
    (lambda d: d.update(name="a\nevent=mode mode=RUNNING"), "name", "printable"),
], ids=["input unit", "input name", "state short", "state missing", "name with newline"])
def test_signals_must_be_the_plants(edit, field, words):
    doc = paper_doc()
    edit(doc)
    err = refusal(sealed(doc))
    assert err.field == field and words in str(err)


def test_integer_of_400_digits_is_refused_naming_the_field():
    text = PAPER_GAINS.read_text().replace("4.78", "9" * 400, 1)
    err = refusal(text)
    assert err.field == "K[0][0]" and "an integer of 400 digits" in str(err)


def test_integer_beyond_the_int_digits_limit_is_refused():
    err = refusal(PAPER_GAINS.read_text().replace("4.78", "7" * 5000, 1))
    assert err.field == "json" and "an integer of 5000 digits" in str(err)


@pytest.mark.parametrize(("old", "field"), [("4.78", "K[0][0]"), ("64.97", "certificate.P[0][0]"),
                                            ("0.0075", "certificate.eps")])
def test_1e308_is_refused_naming_the_field(old, field):
    err = refusal(PAPER_GAINS.read_text().replace(old, "1e308", 1))
    assert err.field == field and "1e+308 is over the magnitude limit" in str(err)


def test_deeply_nested_json_is_refused():
    err = refusal('{"K": [[1, 2, 3, 4]], "design": ' + "[" * 20_000 + "]" * 20_000 + "}")
    assert err.field == "json" and "nested deeper than 16 levels" in str(err)


def test_brackets_inside_strings_are_not_nesting():
    doc = paper_doc()
    doc["description"] = "[" * 100 + "{\\\"" * 50
    assert gains.parse(sealed(doc)).name == "paper-K-star"


def test_text_over_the_size_limit_is_refused_by_parse():
    text = PAPER_GAINS.read_text() + " " * gains.MAX_FILE_BYTES
    assert refusal(text).field == "file"


def test_invalid_utf8_is_refused(tmp_path):
    path = tmp_path / "K.json"
    path.write_bytes(PAPER_GAINS.read_bytes().replace(b"paper-K-star", b"paper-\xff-star"))
    with pytest.raises(gains.GainFileError, match=r"file: not UTF-8 text: byte 0xff at offset"):
        gains.load(path)


def test_100_MB_gain_file_is_refused_before_it_is_read(tmp_path):
    path = tmp_path / "K.json"
    with path.open("wb") as f:
        f.truncate(100 << 30)  # sparse: 100 GB, so reading it whole could never pass
    limit = gains.MAX_FILE_BYTES
    with pytest.raises(gains.GainFileError,
                       match=rf"107374182400 bytes, over the limit of {limit}"):
        gains.load(path)
    with path.open("r+b") as f:
        f.truncate(100 << 20)
    with pytest.raises(gains.GainFileError, match=r"104857600 bytes, over the limit"):
        gains.load(path)


def test_symlink_to_dev_zero_is_refused(tmp_path):
    (tmp_path / "K.json").symlink_to("/dev/zero")
    with pytest.raises(gains.GainFileError, match="not a regular file: a character device"):
        gains.load(tmp_path / "K.json")


def test_fifo_without_a_writer_is_refused_and_does_not_hang(tmp_path):
    fifo = tmp_path / "K.json"
    os.mkfifo(fifo)
    code = f"from rtctl.design import gains; gains.load({str(fifo)!r})"
    try:
        r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True,
                           text=True, timeout=60)
    except subprocess.TimeoutExpired:
        pytest.fail("gains.load of a FIFO with no writer still blocked after 60 s")
    assert "GainFileError" in r.stderr and "not a regular file: a FIFO" in r.stderr


def test_directory_and_missing_path_are_refused(tmp_path):
    with pytest.raises(gains.GainFileError, match="not a regular file: a directory"):
        gains.load(tmp_path)
    with pytest.raises(gains.GainFileError, match="cannot read: No such file or directory"):
        gains.load(tmp_path / "none.json")


def test_save_into_a_missing_directory_is_a_clear_error(tmp_path, paper_gain):
    with pytest.raises(gains.GainFileError, match="cannot write: No such file or directory"):
        gains.save(paper_gain, tmp_path / "none" / "K.json")


# -- hypothesis: mutations of the paper's document ------------------------------------------

HUGE = st.sampled_from([1e308, -1e308, 10**400, 10**600, 1e-320, 1e10, -0.0, 2**63])
JSON_LEAF = st.one_of(st.none(), st.booleans(), st.integers(), HUGE,
                      st.floats(allow_nan=False, allow_infinity=False), st.text(max_size=8))
JSON_VALUE = st.recursive(JSON_LEAF, lambda inner: st.one_of(
    st.lists(inner, max_size=5), st.dictionaries(st.text(max_size=6), inner, max_size=4)),
    max_leaves=12)


def _paths(value, prefix=()):
    """Every (container, key) path into the document, leaves and containers alike."""
    out = []
    items = value.items() if isinstance(value, dict) else (
        enumerate(value) if isinstance(value, list) else ())
    for key, child in items:
        out.append((*prefix, key))
        out.extend(_paths(child, (*prefix, key)))
    return out


def _parent(doc, path):
    for key in path[:-1]:
        doc = doc[key]
    return doc


@st.composite
def mutated(draw, base: dict = PAPER, under: str | None = None) -> dict:
    """1 to 3 mutations of `base`; with `under`, only of what lies under that key."""
    doc = copy.deepcopy(base)
    for _ in range(draw(st.integers(1, 3))):
        paths = [p for p in _paths(doc) if under is None or (p[0] == under and len(p) > 1)]
        if not paths:
            break
        path = draw(st.sampled_from(paths))
        parent, key = _parent(doc, path), path[-1]
        op = draw(st.sampled_from(["drop", "replace", "perturb", "huge", "nest", "swap",
                                   "unit"]))
        if op == "drop":
            del parent[key]
        elif op == "replace":
            parent[key] = draw(JSON_VALUE)
        elif op == "perturb" and isinstance(parent[key], float) and abs(parent[key]) < 1e300:
            parent[key] = parent[key] * draw(st.floats(-3, 3)) + draw(st.floats(-1, 1))
        elif op == "huge":
            parent[key] = draw(HUGE)
        elif op == "nest":
            parent[key] = draw(st.sampled_from([[parent[key]], {"x": parent[key]}]))
        elif op == "swap" and isinstance(doc.get("state"), list) and len(doc["state"]) > 1:
            i, j = draw(st.permutations(range(len(doc["state"]))))[:2]
            doc["state"][i], doc["state"][j] = doc["state"][j], doc["state"][i]
        elif op == "unit" and isinstance(parent[key], dict) and "unit" in parent[key]:
            parent[key]["unit"] = draw(st.sampled_from(["mm", "deg", "rad/s", "m/s", "N*m", ""]))
    if draw(st.booleans()):  # resealed, the mutant gets past the hash to the deeper checks
        doc["sha256"] = gains.canonical_hash(doc)
    return doc


def _verdict(model, text: str):
    """GainFile + report, or the RtctlError that refused it: nothing else may come out."""
    try:
        g = gains.parse(text, "mutant.json")
        est = g.estimator or certify.PAPER_ESTIMATOR
        return g, judge(model, g, 1000.0, 8.0, TOL, with_margin=False, est=est)
    except RtctlError as exc:
        return exc, None


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(mutated())
def test_mutated_documents_are_judged_or_refused_never_crash(model, doc):
    text = json.dumps(doc)
    gain, j = _verdict(model, text)
    if j is not None and j.report.passed:
        # Whatever passes is really certified: every (10) LMI within 1e-6 of its own scale,
        # the set inside the track, the torque within its limit, the loop stable at 1 kHz.
        cert = j.cert
        Q = np.linalg.inv(cert.P)
        for a, bu, bw in zip(model.A, model.Bu, model.Bw, strict=True):
            for w in certify.disturbance_corners(model.w_upper, model.w_lower):
                eig = np.linalg.eigvalsh(certify.lmi10_matrix(a, bu, bw, Q, gain.K @ Q, w,
                                                              cert.tau_inv, cert.eps))
                assert eig[-1] <= 1e-6 * np.max(np.abs(eig))
        assert Q[0, 0] <= model.track_half_length_m**2 * (1 + 1e-6)
        assert certify.saturation(gain.K, cert.P)[0] <= 8.0
        assert max(certify.spectral_radii(model, gain.K, 1000.0)) < 1.0


OBSERVED = json.loads((ROOT / "configs" / "gains" / "paper-observer.json").read_text())


# 80: a judged observer costs ~0.5 s (its lowest safe rate redesigns it for each rate).
@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(mutated(OBSERVED, under="estimator"))
def test_mutated_estimators_are_judged_or_refused_never_crash(model, doc):
    """Whatever estimator object a file holds: refused with its field named, or judged; and
    what passes really makes a stable sampled loop with that estimator at 1 kHz."""
    gain, j = _verdict(model, json.dumps(doc))
    if isinstance(gain, gains.GainFileError):
        assert str(gain).startswith("mutant.json: ") and gain.field
    if j is not None and j.report.passed:
        est = gain.estimator or certify.PAPER_ESTIMATOR
        assert max(certify.spectral_radii(model, gain.K, 1000.0, est)) < 1.0


def observer_doc() -> dict:
    return copy.deepcopy(OBSERVED)


@pytest.mark.parametrize(("edit", "field", "words"), [
    (lambda e: e.update(kind="kalman"), "estimator.kind", "must be one of"),
    (lambda e: e.pop("L"), "estimator.L", "missing"),
    (lambda e: e.update(cutoff_hz=50.0), "estimator.cutoff_hz", "not a field of the observer"),
    (lambda e: e.update(L=e["L"][:3]), "estimator.L", "shape (3, 2), expected (4, 2)"),
    (lambda e: e.update(B=[[1.0, 2.0]] * 4), "estimator.B", "shape (4, 2), expected (4, 1)"),
    (lambda e: e.update(rate_hz=-1000), "estimator.rate_hz", "must be > 0 Hz"),
    (lambda e: e.update(rate_hz=1e12), "estimator.rate_hz", "over the magnitude limit"),
    (lambda e: e["A"][0].__setitem__(0, "1"), "estimator.A[0][0]", "must be a number"),
    (lambda e: e.update(sensor_sigma=[1e-6]), "estimator.sensor_sigma", "[cart m, stick rad]"),
    (lambda e: e.update(process_scale=0), "estimator.process_scale", "must be > 0"),
    (lambda e: e.clear() or e.update(kind="filtered", cutoff_hz=-5), "estimator.cutoff_hz",
     "must be > 0 Hz"),
], ids=["unknown kind", "no L", "a filtered field", "L short", "B wide", "negative rate",
        "huge rate", "a string in A", "one sigma", "zero scale", "negative cutoff"])
def test_bad_estimator_objects_are_refused_naming_the_field(edit, field, words):
    doc = observer_doc()
    edit(doc["estimator"])
    err = refusal(sealed(doc))
    assert err.field == field and words in str(err), str(err)


def test_an_edited_observer_gain_breaks_the_hash():
    doc = observer_doc()
    doc["estimator"]["L"][3][1] *= 2
    assert refusal(json.dumps(doc)).field == "sha256"


NUMBERS = [("K", (0, i)) for i in range(4)] + [
    ("P", (i, j)) for i in range(4) for j in range(i, 4)] + [("tau_inv", ()), ("eps", ())]


def _half_unit(key: str) -> float:
    return PAPER["certificate"]["rounding"][key]


@settings(max_examples=200, deadline=None)
@given(st.sampled_from(NUMBERS), st.floats(1.01, 1e4), st.sampled_from([-1, 1]))
def test_certificate_perturbed_beyond_its_printed_rounding_is_never_verified(
        model, number, factor, sign):
    """Off its printed digits by more than the half-unit claimed: refused, whatever the size."""
    key, idx = number
    doc = paper_doc()
    delta = sign * factor * _half_unit(key)
    new = None
    if key == "K":
        doc["K"][0][idx[1]] = new = doc["K"][0][idx[1]] + delta
    elif key == "P":
        i, j = idx
        P = doc["certificate"]["P"]
        P[i][j] = new = P[i][j] + delta
        P[j][i] = new
    else:
        doc["certificate"][key] = new = doc["certificate"][key] + delta
    on_grid = Decimal(repr(new)) % Decimal(repr(2 * _half_unit(key))) == 0
    gain, j = _verdict(model, sealed(doc))
    assert j is None or not j.report.passed or on_grid, (number, new, gain)
    if not on_grid:  # refused before any check: by its rounding claim, or P is not P > 0
        assert isinstance(gain, gains.GainFileError), (number, new)
        assert gain.field in (f"certificate.rounding.{key}", "certificate.P"), gain


@settings(max_examples=100, deadline=None)
@given(st.sampled_from(["K", "P", "tau_inv", "eps"]), st.floats(1.001, 1e12))
def test_rounding_claims_beyond_the_printed_digits_are_refused(claim_key, factor):
    doc = paper_doc()
    claim = _half_unit(claim_key) * factor
    doc["certificate"]["rounding"][claim_key] = claim
    if math.isfinite(claim):
        err = refusal(sealed(doc))
        assert err.field == f"certificate.rounding.{claim_key}"


def _timing_edit(key, value):
    return lambda d: d["timing"].update({key: value})


@pytest.mark.parametrize(("edit", "field", "words"), [
    (lambda d: d.update(timing=[1, 2]), "timing", "must be an object"),
    (lambda d: d["timing"].update(spare=1), "timing.spare", "unknown key"),
    (lambda d: d["timing"].pop("P"), "timing.P", "missing"),
    (_timing_edit("max_stall_periods", -1), "timing.max_stall_periods", "whole number 0..100"),
    (_timing_edit("max_lost_replies", 2.5), "timing.max_lost_replies", "whole number"),
    (_timing_edit("min_spacing_cycles", True), "timing.min_spacing_cycles", "whole number"),
    (_timing_edit("rate_hz", 0), "timing.rate_hz", "positive rate (Hz)"),
    (_timing_edit("P", [[1.0, 0.0]]), "timing.P", "not square"),
    (_timing_edit("P", [[1.0, 2.0], [0.0, 1.0]]), "timing.P", "not symmetric"),
])
def test_bad_timing_objects_are_refused_naming_the_field(edit, field, words):
    doc = paper_doc()
    edit(doc)
    err = refusal(sealed(doc))
    assert err.field == field and words in str(err), str(err)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(mutated(PAPER, under="timing"))
def test_mutated_timing_certificates_hold_or_are_reported_not_holding(model, doc):
    """Whatever timing object a file holds: refused with its field named, or judged; and a
    verdict that it holds is true: the stored P decays through every certified event."""
    from rtctl.design import timing

    gain, j = _verdict(model, json.dumps(doc))
    if isinstance(gain, gains.GainFileError):
        assert str(gain).startswith("mutant.json: ") and gain.field
    if j is not None and j.timing_holds:
        assert all(c.passed for c in timing.check(model, gain.K, certify.PAPER_ESTIMATOR,
                                                  gain.timing))
        assert gain.timing.rate_hz == 1000.0
