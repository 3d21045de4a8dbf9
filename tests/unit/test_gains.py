"""The K.json format: round trip, and a clear error naming the field for every bad input."""

from __future__ import annotations

import json
from collections.abc import Callable

import numpy as np
import pytest

from rtctl.design import gains

from ..conftest import PAPER_GAINS


def _doc() -> dict:
    return json.loads(PAPER_GAINS.read_text())


def _rehash(doc: dict) -> dict:
    doc["sha256"] = gains.canonical_hash(doc)
    return doc


def test_round_trip_keeps_every_number(tmp_path, paper_gain):
    path = tmp_path / "K.json"
    sha = gains.save(paper_gain, path)
    again = gains.load(path)
    assert again.sha256 == sha == paper_gain.sha256
    assert np.array_equal(again.K, paper_gain.K)
    assert np.array_equal(again.cert.P, paper_gain.cert.P)
    assert again.rounding == paper_gain.rounding
    assert not list(tmp_path.glob(".K.json.*"))  # no temp file left behind


def test_bare_K_is_read_without_certificate():
    g = gains.parse('{"K": [[1, 2, 3, 4]]}', "bare.json")
    assert g.cert is None and g.K.shape == (1, 4)


def _set(path: tuple, value) -> Callable[[dict], dict]:
    def edit(doc: dict) -> dict:
        target = doc
        for key in path[:-1]:
            target = target[key]
        target[path[-1]] = value
        return _rehash(doc)
    return edit


def _drop(key: str) -> Callable[[dict], dict]:
    def edit(doc: dict) -> dict:
        del doc[key]
        return _rehash(doc)
    return edit


P_ASYM = [[64.97, 16.3, 41.73, 3.6], [16.21, 20.06, 35.19, 4.72],
          [41.73, 35.19, 87.73, 8.26], [3.6, 4.72, 8.26, 1.18]]
P_INDEF = [[1, 0, 0, 0], [0, -1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]

CASES = [
    ("missing schema", _drop("schema"), "schema", "missing"),
    ("unknown schema", _set(("schema",), "rtctl.gains/2"), "schema", "unknown schema"),
    ("missing K", _drop("K"), "K", "missing"),
    ("missing hash", lambda d: (d.pop("sha256"), d)[1], "sha256", "missing"),
    ("unknown key", _set(("Kp",), 1), "Kp", "unknown key"),
    ("K wrong shape", _set(("K",), [[1, 2, 3]]), "K", "does not match"),
    ("K ragged", _set(("K",), [[1, 2, 3, 4], [1]]), "K", "equally long"),
    ("K not a matrix", _set(("K",), [1, 2, 3, 4]), "K", "list of rows"),
    ("K string", _set(("K",), [["a", 2, 3, 4]]), "K[0][0]", "must be a number"),
    ("K boolean", _set(("K",), [[True, 2, 3, 4]]), "K[0][0]", "must be a number"),
    ("P wrong shape", _set(("certificate", "P"), [[1, 0], [0, 1]]), "certificate.P", "shape"),
    ("P not symmetric", _set(("certificate", "P"), P_ASYM), "certificate.P", "not symmetric"),
    ("P indefinite", _set(("certificate", "P"), P_INDEF), "certificate.P", "positive definite"),
    ("tau_inv missing", lambda d: (d["certificate"].pop("tau_inv"), _rehash(d))[1],
     "certificate.tau_inv", "missing"),
    ("eps not a number", _set(("certificate", "eps"), "small"), "certificate.eps", "number"),
    ("rounding it lacks", _set(("certificate", "rounding", "K"), 0.05),
     "certificate.rounding.K", "claims rounding"),
    ("state unit missing", _set(("state",), [{"name": "x_c"}] * 4), "state[0]", "unit"),
]


@pytest.mark.parametrize(("case", "edit", "field", "words"), CASES, ids=[c[0] for c in CASES])
def test_malformed_file_names_the_field(case, edit, field, words):
    text = json.dumps(edit(_doc()))
    with pytest.raises(gains.GainFileError) as err:
        gains.parse(text, "bad.json")
    assert err.value.field == field
    assert words in str(err.value)
    assert str(err.value).startswith("bad.json: ")


@pytest.mark.parametrize("token", ["NaN", "Infinity", "-Infinity"])
def test_non_finite_numbers_are_refused(token):
    text = PAPER_GAINS.read_text().replace("4.78", token, 1)
    with pytest.raises(gains.GainFileError, match=f"{token} is not a number"):
        gains.parse(text, "bad.json")


def test_huge_number_overflowing_to_inf_is_refused():
    doc = _doc()
    text = json.dumps(_rehash(doc)).replace("4.78", "1e999", 1)
    with pytest.raises(gains.GainFileError) as err:
        gains.parse(text, "bad.json")
    assert err.value.field == "K[0][0]" and "must be finite" in str(err.value)


def test_edited_content_fails_the_hash():
    doc = _doc()
    doc["K"][0][0] = 4.79
    with pytest.raises(gains.GainFileError) as err:
        gains.parse(json.dumps(doc), "bad.json")
    assert err.value.field == "sha256" and "hash mismatch" in str(err.value)


@pytest.mark.parametrize("text", ["", "{", "[1, 2]", '"K"'])
def test_not_a_gain_document(text):
    with pytest.raises(gains.GainFileError) as err:
        gains.parse(text, "bad.json")
    assert err.value.field in ("json", "document")


def test_unreadable_file(tmp_path):
    with pytest.raises(gains.GainFileError, match="cannot read"):
        gains.load(tmp_path / "nope.json")
