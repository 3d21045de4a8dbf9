# Over 450 lines: the rtctl.gains/1 parser and writer together, so they cannot drift.
"""The `rtctl.gains/1` gain file (K.json): strict parsing, canonical hashing, atomic writes.

A gain file holds K (m×n) with the names and units of its state and input, the Lyapunov
certificate of Theorem 1 (P, τ1⁻¹, ε̂, γ0), the estimator K was certified with (optional:
without one the daemon runs its config's `[estimator]`), how it was designed (vertices, disturbance
bounds, constraints, weights), the solver and what it said, what was checked, and a
SHA-256 of its canonical content. A bare `{"K": [[...]]}` is also read: it carries no
certificate, and `rtctl gains verify` then searches one for that fixed K.

Every malformed input is refused with a `GainFileError` that names the file and the field,
before anything is computed from it: reads and texts are bounded in size and nesting, numbers
in magnitude, and the state and input must be the plant's, name for name and unit for unit.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from decimal import Decimal
from pathlib import Path
from typing import Any

import numpy as np

from rtctl.config import EstimatorKind
from rtctl.design.certify import Certificate
from rtctl.design.estimator_model import EstimatorSpec, ObserverGain
from rtctl.design.gain_text import MAX_FILE_BYTES, GainFileError, read_text
from rtctl.design.plant import INPUT_NAMES, INPUT_UNITS, STATE_NAMES, STATE_UNITS
from rtctl.design.timing import TimingCertificate
from rtctl.files import write_atomically

SCHEMA = "rtctl.gains/1"
TOP_LEVEL_KEYS = {
    "schema", "name", "description", "state", "input", "K", "certificate", "estimator",
    "design", "solver", "checks", "timing", "sha256",
}
TIMING_KEYS = {"rate_hz", "max_stall_periods", "max_lost_replies", "min_spacing_cycles", "P"}
MAX_TIMING_EVENT = 100  # periods stalled, replies lost in a row: beyond any drive's deadline
MAX_SPACING_CYCLES = 1_000_000
CERTIFICATE_KEYS = {"P", "tau_inv", "eps", "gamma0", "rounding"}
ESTIMATOR_KEYS = {
    EstimatorKind.FINITE_DIFFERENCE: {"kind"},
    EstimatorKind.FILTERED: {"kind", "cutoff_hz"},
    EstimatorKind.OBSERVER: {"kind", "rate_hz", "A", "B", "L", "sensor_sigma", "process_scale"},
}
MAX_RATE_HZ = 100_000.0  # the top of certify's rate scan
ROUNDED_FIELDS = ("K", "P", "tau_inv", "eps")
SYMMETRY_RTOL = 1e-9
MAX_JSON_DEPTH = 16  # nested arrays/objects; the format needs 5 (design.A is q x n x n)
MAX_NAME_CHARS = 100
# The least int-digits limit Python can be set to: int() never refuses within it, whatever
# PYTHONINTMAXSTRDIGITS says, and a longer integer is refused before it is converted.
MAX_INT_DIGITS = 640
# |entry| of K, P and the certificate's scalars. The paper's are below 100; 1e9 is beyond any
# gain this rig can use and keeps the checks' products (K Q K', A Q) far from overflow.
MAX_MAGNITUDE = 1e9
# A JSON string (skipped whole, escapes included) or a bracket: enough to count nesting.
_JSON_NESTING = re.compile(r'"(?:[^"\\]++|\\.)*+"|[\[\]{}]')


@dataclass
class GainFile:
    K: np.ndarray
    cert: Certificate | None
    name: str = ""
    description: str = ""
    state: list[dict[str, str]] = field(default_factory=lambda: _signals(STATE_NAMES, STATE_UNITS))
    input: list[dict[str, str]] = field(default_factory=lambda: _signals(INPUT_NAMES, INPUT_UNITS))
    rounding: dict[str, float] | None = None
    estimator: EstimatorSpec | None = None
    design: dict[str, Any] = field(default_factory=dict)
    solver: dict[str, Any] = field(default_factory=dict)
    checks: dict[str, Any] = field(default_factory=dict)
    timing: TimingCertificate | None = None  # the loop's tolerance of timing faults
    sha256: str = ""

    @property
    def id(self) -> str:
        """Short identifier: the name and the first 12 hex digits of the content hash."""
        return f"{self.name or 'unnamed'}@{self.sha256[:12]}" if self.sha256 else self.name


def _signals(names: tuple[str, ...], units: tuple[str, ...]) -> list[dict[str, str]]:
    return [{"name": n, "unit": u} for n, u in zip(names, units, strict=True)]


def canonical_hash(doc: dict[str, Any]) -> str:
    """SHA-256 of the document without its `sha256` key, as sorted, compact JSON."""
    body = {k: v for k, v in doc.items() if k != "sha256"}
    text = json.dumps(body, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode()).hexdigest()


def to_document(gain: GainFile) -> dict[str, Any]:
    doc: dict[str, Any] = {
        "schema": SCHEMA,
        "name": gain.name,
        "description": gain.description,
        "state": gain.state,
        "input": gain.input,
        "K": gain.K.tolist(),
    }
    if gain.cert is not None:
        cert: dict[str, Any] = {
            "P": gain.cert.P.tolist(),
            "tau_inv": gain.cert.tau_inv,
            "eps": gain.cert.eps,
            "gamma0": gain.cert.gamma0,
        }
        if gain.rounding:
            cert["rounding"] = gain.rounding
        doc["certificate"] = cert
    if gain.estimator is not None:
        doc["estimator"] = estimator_document(gain.estimator)
    for key in ("design", "solver", "checks"):
        if getattr(gain, key):
            doc[key] = getattr(gain, key)
    if gain.timing is not None:
        t = gain.timing
        doc["timing"] = {"rate_hz": t.rate_hz, "max_stall_periods": t.max_stall_periods,
                         "max_lost_replies": t.max_lost_replies,
                         "min_spacing_cycles": t.min_spacing_cycles, "P": t.P.tolist()}
    doc["sha256"] = canonical_hash(doc)
    return doc


def estimator_document(spec: EstimatorSpec) -> dict[str, Any]:
    doc: dict[str, Any] = {"kind": str(spec.kind)}
    if spec.kind == EstimatorKind.FILTERED:
        doc["cutoff_hz"] = spec.cutoff_hz
    elif spec.kind == EstimatorKind.OBSERVER and spec.observer is not None:
        o = spec.observer
        doc.update(rate_hz=o.rate_hz, A=[list(r) for r in o.A], B=[[b] for b in o.B],
                   L=[list(r) for r in o.L], sensor_sigma=list(o.sensor_sigma),
                   process_scale=o.process_scale)
    return doc


def dumps(gain: GainFile) -> str:
    return json.dumps(to_document(gain), indent=2, allow_nan=False) + "\n"


def save(gain: GainFile, path: str | Path) -> str:
    """Write atomically (temp file, fsync, rename); returns the content hash."""
    text = dumps(gain)
    write_atomically(path, text, lambda why: GainFileError(str(path), "file", why))
    return json.loads(text)["sha256"]


def load(path: str | Path) -> GainFile:
    return parse(read_text(path), str(path))


def parse(text: str, source: str = "<gains>") -> GainFile:
    """A gain file from its text (a file's, or what the control socket received)."""
    if len(text) > MAX_FILE_BYTES:
        raise GainFileError(source, "file", f"{len(text)} characters, over the limit of "
                            f"{MAX_FILE_BYTES} for a gain file (a few kB)")
    _check_nesting(text, source)
    try:
        doc = json.loads(text, parse_constant=_reject_constant(source),
                         parse_int=_bounded_int(source))
    except json.JSONDecodeError as exc:
        raise GainFileError(source, "json", f"not valid JSON: {exc}") from None
    if not isinstance(doc, dict):
        raise GainFileError(source, "document", "must be a JSON object")
    if set(doc) == {"K"}:
        return GainFile(K=_matrix(doc["K"], source, "K"), cert=None, name="bare K")
    return _parse_document(doc, source)


def _check_nesting(text: str, source: str) -> None:
    """Refuse deep nesting before json.loads, whose recursion would overflow the stack."""
    depth = 0
    for token in _JSON_NESTING.finditer(text):
        bracket = token.group()
        if bracket in "[{":
            depth += 1
            if depth > MAX_JSON_DEPTH:
                raise GainFileError(source, "json", f"nested deeper than {MAX_JSON_DEPTH} levels"
                                    f" (at character {token.start()})")
        elif bracket in "]}":
            depth -= 1


def _bounded_int(source: str):
    def parse_int(digits: str) -> int:
        if len(digits) > MAX_INT_DIGITS:
            raise GainFileError(source, "json", f"an integer of {len(digits)} digits; a gain "
                                f"file's numbers have at most {MAX_INT_DIGITS}")
        return int(digits)
    return parse_int


def _reject_constant(source: str):
    def reject(name: str) -> float:
        raise GainFileError(source, "json", f"{name} is not a number a gain file may hold")
    return reject


def _parse_document(doc: dict[str, Any], source: str) -> GainFile:
    unknown = sorted(set(doc) - TOP_LEVEL_KEYS)
    if unknown:
        raise GainFileError(source, unknown[0], f"unknown key; known: {sorted(TOP_LEVEL_KEYS)}")
    if "schema" not in doc:
        raise GainFileError(source, "schema", f"missing (expected {SCHEMA!r})")
    if doc["schema"] != SCHEMA:
        raise GainFileError(source, "schema",
                            f"unknown schema {doc['schema']!r}; this rtctl reads {SCHEMA!r}")
    for key in ("K", "sha256"):
        if key not in doc:
            raise GainFileError(source, key, "missing")
    K = _matrix(doc["K"], source, "K")
    state = _signal_list(doc.get("state"), source, "state", STATE_NAMES, STATE_UNITS)
    inputs = _signal_list(doc.get("input"), source, "input", INPUT_NAMES, INPUT_UNITS)
    if K.shape != (len(inputs), len(state)):
        raise GainFileError(source, "K", f"shape {K.shape} does not match {len(inputs)} input(s)"
                            f" x {len(state)} state(s)")
    cert, rounding = None, None
    if doc.get("certificate") is not None:
        cert, rounding = _certificate(doc["certificate"], source, K)
    estimator = None
    if doc.get("estimator") is not None:
        estimator = _estimator(doc["estimator"], source, len(state), len(inputs))
    timing = None
    if doc.get("timing") is not None:
        timing = _timing(doc["timing"], source)
    for key in ("design", "solver", "checks"):
        if not isinstance(doc.get(key, {}), dict):
            raise GainFileError(source, key, "must be an object")
    for key in ("name", "description"):
        text = doc.get(key, "")
        if not isinstance(text, str):
            raise GainFileError(source, key, "must be a string")
        if not text.isprintable():  # the name goes into log lines: no newlines, no surrogates
            raise GainFileError(source, key, "must be printable text on one line")
    if len(doc.get("name", "")) > MAX_NAME_CHARS:
        raise GainFileError(source, "name", f"longer than {MAX_NAME_CHARS} characters")
    try:
        actual = canonical_hash(doc)
    except ValueError:
        raise GainFileError(source, "sha256", "content holds a non-finite number") from None
    if doc["sha256"] != actual:
        raise GainFileError(source, "sha256",
                            f"hash mismatch: file says {doc['sha256']!r}, content is {actual!r}"
                            " (edited after it was written?)")
    return GainFile(
        K=K, cert=cert, name=doc.get("name", ""), description=doc.get("description", ""),
        state=state, input=inputs, rounding=rounding, estimator=estimator,
        design=doc.get("design", {}),
        solver=doc.get("solver", {}), checks=doc.get("checks", {}), timing=timing,
        sha256=doc["sha256"],
    )


def _number(value: Any, source: str, name: str, limit: float = MAX_MAGNITUDE) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise GainFileError(source, name, f"must be a number, got {value!r}")
    if isinstance(value, float) and not math.isfinite(value):
        raise GainFileError(source, name, f"must be finite, got {value!r}")
    if abs(value) > limit:  # exact for any int, no float conversion yet
        shown = f"an integer of {len(str(abs(value)))} digits" if isinstance(value, int) \
            else f"{value:g}"
        raise GainFileError(source, name, f"{shown} is over the magnitude limit of {limit:g}")
    return float(value)


def _matrix(value: Any, source: str, name: str) -> np.ndarray:
    if not isinstance(value, list) or not value or not all(isinstance(r, list) for r in value):
        raise GainFileError(source, name, "must be a non-empty list of rows (list of lists)")
    widths = {len(r) for r in value}
    if len(widths) != 1 or 0 in widths:
        raise GainFileError(source, name, f"rows must be non-empty and equally long, got "
                            f"{sorted(widths)[:8]}")
    return np.array([
        [_number(x, source, f"{name}[{i}][{j}]") for j, x in enumerate(row)]
        for i, row in enumerate(value)
    ])


def _signal_list(value: Any, source: str, name: str, names: tuple[str, ...],
                 units: tuple[str, ...]) -> list[dict[str, str]]:
    """The state or input list: exactly the plant's names, in its order, in its units."""
    if value is None:
        raise GainFileError(source, name, f"missing (expected {_signals(names, units)})")
    if not isinstance(value, list):
        raise GainFileError(source, name, "must be a list of {name, unit}")
    for i, item in enumerate(value):
        if (not isinstance(item, dict) or set(item) != {"name", "unit"}
                or not all(isinstance(v, str) for v in item.values())):
            raise GainFileError(source, f"{name}[{i}]", "must be {\"name\": str, \"unit\": str}")
    for i, (item, want_name, want_unit) in enumerate(zip(value, names, units, strict=False)):
        if item["name"] != want_name:
            raise GainFileError(source, f"{name}[{i}]",
                                f"name {item['name']!r}, expected {want_name!r}")
        if item["unit"] != want_unit:
            raise GainFileError(source, f"{name}[{i}]",
                                f"unit {item['unit']!r} of {want_name!r}, expected {want_unit!r}")
    if len(value) != len(names):
        raise GainFileError(source, name, f"{len(value)} entries, expected {len(names)}: "
                            + ", ".join(names))
    return value


def _keyed_object(value: Any, source: str, where: str, known: set[str],
                  required: Sequence[str]) -> None:
    """`where` is an object of `known` keys with every one of `required` (the first
    missing one, in that order, is named)."""
    if not isinstance(value, dict):
        raise GainFileError(source, where, "must be an object")
    unknown = sorted(set(value) - known)
    if unknown:
        raise GainFileError(source, f"{where}.{unknown[0]}",
                            f"unknown key; known: {sorted(known)}")
    for key in required:
        if key not in value:
            raise GainFileError(source, f"{where}.{key}", "missing")


def _certificate(value: Any, source: str, K: np.ndarray
                 ) -> tuple[Certificate, dict[str, float] | None]:
    where = "certificate"
    _keyed_object(value, source, where, CERTIFICATE_KEYS, ("P", "tau_inv", "eps", "gamma0"))
    P = _matrix(value["P"], source, f"{where}.P")
    n = K.shape[1]
    if P.shape != (n, n):
        raise GainFileError(source, f"{where}.P", f"shape {P.shape}, expected ({n}, {n})")
    if not np.allclose(P, P.T, rtol=SYMMETRY_RTOL, atol=0.0):
        i, j = np.unravel_index(np.argmax(np.abs(P - P.T)), P.shape)
        raise GainFileError(source, f"{where}.P",
                            f"not symmetric: P[{i}][{j}] = {P[i, j]} but P[{j}][{i}] = {P[j, i]}")
    lam_min = float(np.linalg.eigvalsh(P)[0])
    if lam_min <= 0:
        raise GainFileError(source, f"{where}.P",
                            f"not positive definite: smallest eigenvalue {lam_min:.3g}")
    cert = Certificate(
        P=P,
        tau_inv=_number(value["tau_inv"], source, f"{where}.tau_inv"),
        eps=_number(value["eps"], source, f"{where}.eps"),
        gamma0=_number(value["gamma0"], source, f"{where}.gamma0"),
    )
    rounding = None
    if "rounding" in value:
        rounding = _rounding(value["rounding"], source, {"K": K, "P": P, "tau_inv": cert.tau_inv,
                                                         "eps": cert.eps})
    return cert, rounding


def _timing(value: Any, source: str) -> TimingCertificate:
    """The timing certificate: its tolerance as counts, its P square and symmetric (whether
    P holds for this K and estimator is `gains verify`'s check, not the parser's)."""
    where = "timing"
    _keyed_object(value, source, where, TIMING_KEYS, sorted(TIMING_KEYS))
    counts = {}
    for key, top in (("max_stall_periods", MAX_TIMING_EVENT),
                     ("max_lost_replies", MAX_TIMING_EVENT),
                     ("min_spacing_cycles", MAX_SPACING_CYCLES)):
        v = value[key]
        if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= top:
            raise GainFileError(source, f"{where}.{key}", f"must be a whole number 0..{top}")
        counts[key] = v
    rate = _number(value["rate_hz"], source, f"{where}.rate_hz", MAX_RATE_HZ)
    if rate <= 0:
        raise GainFileError(source, f"{where}.rate_hz", "must be a positive rate (Hz)")
    P = _matrix(value["P"], source, f"{where}.P")
    if P.shape[0] != P.shape[1]:
        raise GainFileError(source, f"{where}.P", f"shape {P.shape} is not square")
    if not np.allclose(P, P.T, rtol=SYMMETRY_RTOL, atol=0.0):
        raise GainFileError(source, f"{where}.P", "not symmetric")
    return TimingCertificate(rate_hz=rate, P=P, **counts)


def _estimator(value: Any, source: str, n: int, m: int) -> EstimatorSpec:
    """The estimator object: its kind, and exactly that kind's fields."""
    where = "estimator"
    if not isinstance(value, dict):
        raise GainFileError(source, where, "must be an object")
    kinds = [str(k) for k in EstimatorKind]
    kind = value.get("kind")
    if kind not in kinds:
        raise GainFileError(source, f"{where}.kind", f"must be one of {kinds}, got {kind!r}")
    keys = ESTIMATOR_KEYS[EstimatorKind(kind)]
    unknown = sorted(set(value) - keys)
    if unknown:
        raise GainFileError(source, f"{where}.{unknown[0]}",
                            f"not a field of the {kind} estimator; its fields: {sorted(keys)}")
    missing = sorted(keys - set(value))
    if missing:
        raise GainFileError(source, f"{where}.{missing[0]}", f"missing (the {kind} estimator "
                            f"needs {sorted(keys)})")
    if kind == EstimatorKind.FINITE_DIFFERENCE:
        return EstimatorSpec(kind)
    if kind == EstimatorKind.FILTERED:
        cutoff = _number(value["cutoff_hz"], source, f"{where}.cutoff_hz", limit=MAX_RATE_HZ)
        if cutoff <= 0:
            raise GainFileError(source, f"{where}.cutoff_hz", f"must be > 0 Hz, got {cutoff:g}")
        return EstimatorSpec(kind, cutoff_hz=cutoff)
    rate = _number(value["rate_hz"], source, f"{where}.rate_hz", limit=MAX_RATE_HZ)
    if rate <= 0:
        raise GainFileError(source, f"{where}.rate_hz", f"must be > 0 Hz, got {rate:g}")
    shapes = {"A": (n, n), "B": (n, m), "L": (n, 2)}
    mats = {}
    for key, shape in shapes.items():
        mats[key] = _matrix(value[key], source, f"{where}.{key}")
        if mats[key].shape != shape:
            raise GainFileError(source, f"{where}.{key}",
                                f"shape {mats[key].shape}, expected {shape}")
    sigma = value["sensor_sigma"]
    if not isinstance(sigma, list) or len(sigma) != 2:
        raise GainFileError(source, f"{where}.sensor_sigma", "must be [cart m, stick rad]")
    sig = tuple(_number(v, source, f"{where}.sensor_sigma[{i}]") for i, v in enumerate(sigma))
    if min(sig) <= 0:
        raise GainFileError(source, f"{where}.sensor_sigma",
                            f"must be > 0 (a noiseless sensor makes no filter), got {list(sig)}")
    scale = _number(value["process_scale"], source, f"{where}.process_scale")
    if scale <= 0:
        raise GainFileError(source, f"{where}.process_scale", f"must be > 0, got {scale:g}")
    return EstimatorSpec(kind, observer=ObserverGain(
        rate_hz=rate, A=tuple(tuple(map(float, r)) for r in mats["A"]),
        B=tuple(float(b) for b in mats["B"][:, 0]),
        L=tuple(tuple(map(float, r)) for r in mats["L"]),
        sensor_sigma=(sig[0], sig[1]), process_scale=scale))


def printed_half_unit(values: Any) -> Decimal:
    """Half a unit of the last digit printed among `values`: 0.005 for [4.78, 3.6].

    Read off the values themselves (their shortest decimal form, as JSON writes them), so a
    claim can be held against the digits the numbers really have. Zeros show no digit.
    """
    exponents = [Decimal(repr(float(v))).normalize().as_tuple().exponent
                 for v in np.ravel(values) if v != 0]
    return Decimal(5).scaleb(min(exponents, default=0) - 1)


def _rounding(value: Any, source: str, printed: dict[str, Any]) -> dict[str, float]:
    """Half-units of the last printed digit; each at most what the values' digits allow."""
    where = "certificate.rounding"
    if not isinstance(value, dict):
        raise GainFileError(source, where, "must be an object of half-units")
    out: dict[str, float] = {}
    for key, half in value.items():
        if key not in ROUNDED_FIELDS:
            raise GainFileError(source, f"{where}.{key}", f"unknown; known: {ROUNDED_FIELDS}")
        h = _number(half, source, f"{where}.{key}", limit=sys.float_info.max)
        if h <= 0:
            raise GainFileError(source, f"{where}.{key}", f"must be > 0, got {h}")
        most = printed_half_unit(printed[key])
        if Decimal(repr(h)) > most:
            raise GainFileError(source, f"{where}.{key}",
                                f"half-unit {h:g} claims rounding the values do not have: "
                                f"{key} is printed to digits of half-unit {most:g}")
        out[key] = h
    return out
