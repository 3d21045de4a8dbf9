"""The `rtctl.gains/1` gain file (K.json): strict parsing, canonical hashing, atomic writes.

A gain file holds K (m×n) with the names and units of its state and input, the Lyapunov
certificate of Theorem 1 (P, τ1⁻¹, ε̂, γ0), how it was designed (vertices, disturbance
bounds, constraints, weights), the solver and what it said, what was checked, and a
SHA-256 of its canonical content. A bare `{"K": [[...]]}` is also read: it carries no
certificate, and `rtctl gains verify` then searches one for that fixed K.

Every malformed input is refused with a `GainFileError` that names the file and the field.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from rtctl.certify import Certificate
from rtctl.errors import RtctlError
from rtctl.plant import INPUT_NAMES, INPUT_UNITS, STATE_NAMES, STATE_UNITS

SCHEMA = "rtctl.gains/1"
TOP_LEVEL_KEYS = {
    "schema", "name", "description", "state", "input", "K", "certificate", "design",
    "solver", "checks", "sha256",
}
CERTIFICATE_KEYS = {"P", "tau_inv", "eps", "gamma0", "rounding"}
ROUNDED_FIELDS = ("K", "P", "tau_inv", "eps")
SYMMETRY_RTOL = 1e-9


class GainFileError(RtctlError, ValueError):
    """A gain file that cannot be used; `field` names the offending entry."""

    def __init__(self, source: str, field_name: str, message: str) -> None:
        super().__init__(f"{source}: {field_name}: {message}")
        self.source = source
        self.field = field_name


@dataclass
class GainFile:
    K: np.ndarray
    cert: Certificate | None
    name: str = ""
    description: str = ""
    state: list[dict[str, str]] = field(default_factory=lambda: _signals(STATE_NAMES, STATE_UNITS))
    input: list[dict[str, str]] = field(default_factory=lambda: _signals(INPUT_NAMES, INPUT_UNITS))
    rounding: dict[str, float] | None = None
    design: dict[str, Any] = field(default_factory=dict)
    solver: dict[str, Any] = field(default_factory=dict)
    checks: dict[str, Any] = field(default_factory=dict)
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
    for key in ("design", "solver", "checks"):
        if getattr(gain, key):
            doc[key] = getattr(gain, key)
    doc["sha256"] = canonical_hash(doc)
    return doc


def dumps(gain: GainFile) -> str:
    return json.dumps(to_document(gain), indent=2, allow_nan=False) + "\n"


def save(gain: GainFile, path: str | Path) -> str:
    """Write atomically (temp file, fsync, rename); returns the content hash."""
    path = Path(path)
    text = dumps(gain)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent or ".")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return json.loads(text)["sha256"]


def load(path: str | Path) -> GainFile:
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise GainFileError(str(path), "file", f"cannot read: {exc.strerror}") from None
    return parse(text, str(path))


def parse(text: str, source: str = "<gains>") -> GainFile:
    try:
        doc = json.loads(text, parse_constant=_reject_constant(source))
    except json.JSONDecodeError as exc:
        raise GainFileError(source, "json", f"not valid JSON: {exc}") from None
    if not isinstance(doc, dict):
        raise GainFileError(source, "document", "must be a JSON object")
    if set(doc) == {"K"}:
        return GainFile(K=_matrix(doc["K"], source, "K"), cert=None, name="bare K")
    return _parse_document(doc, source)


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
    for key in ("design", "solver", "checks"):
        if not isinstance(doc.get(key, {}), dict):
            raise GainFileError(source, key, "must be an object")
    for key in ("name", "description"):
        if not isinstance(doc.get(key, ""), str):
            raise GainFileError(source, key, "must be a string")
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
        state=state, input=inputs, rounding=rounding, design=doc.get("design", {}),
        solver=doc.get("solver", {}), checks=doc.get("checks", {}), sha256=doc["sha256"],
    )


def _number(value: Any, source: str, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise GainFileError(source, name, f"must be a number, got {value!r}")
    if not math.isfinite(value):
        raise GainFileError(source, name, f"must be finite, got {value!r}")
    return float(value)


def _matrix(value: Any, source: str, name: str) -> np.ndarray:
    if not isinstance(value, list) or not value or not all(isinstance(r, list) for r in value):
        raise GainFileError(source, name, "must be a non-empty list of rows (list of lists)")
    widths = {len(r) for r in value}
    if len(widths) != 1 or 0 in widths:
        raise GainFileError(source, name, f"rows must be non-empty and equally long, got {widths}")
    return np.array([
        [_number(x, source, f"{name}[{i}][{j}]") for j, x in enumerate(row)]
        for i, row in enumerate(value)
    ])


def _signal_list(value: Any, source: str, name: str, default_names: tuple[str, ...],
                 default_units: tuple[str, ...]) -> list[dict[str, str]]:
    if value is None:
        return _signals(default_names, default_units)
    if not isinstance(value, list):
        raise GainFileError(source, name, "must be a list of {name, unit}")
    for i, item in enumerate(value):
        if (not isinstance(item, dict) or set(item) != {"name", "unit"}
                or not all(isinstance(v, str) for v in item.values())):
            raise GainFileError(source, f"{name}[{i}]", "must be {\"name\": str, \"unit\": str}")
    return value


def _certificate(value: Any, source: str, K: np.ndarray
                 ) -> tuple[Certificate, dict[str, float] | None]:
    where = "certificate"
    if not isinstance(value, dict):
        raise GainFileError(source, where, "must be an object")
    unknown = sorted(set(value) - CERTIFICATE_KEYS)
    if unknown:
        raise GainFileError(source, f"{where}.{unknown[0]}",
                            f"unknown key; known: {sorted(CERTIFICATE_KEYS)}")
    for key in ("P", "tau_inv", "eps", "gamma0"):
        if key not in value:
            raise GainFileError(source, f"{where}.{key}", "missing")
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


def _rounding(value: Any, source: str, printed: dict[str, Any]) -> dict[str, float]:
    """Half-units of the last printed digit; each must match the digits the values have."""
    where = "certificate.rounding"
    if not isinstance(value, dict):
        raise GainFileError(source, where, "must be an object of half-units")
    out: dict[str, float] = {}
    for key, half in value.items():
        if key not in ROUNDED_FIELDS:
            raise GainFileError(source, f"{where}.{key}", f"unknown; known: {ROUNDED_FIELDS}")
        h = _number(half, source, f"{where}.{key}")
        if h <= 0:
            raise GainFileError(source, f"{where}.{key}", f"must be > 0, got {h}")
        steps = np.asarray(printed[key], float) / (2 * h)
        if not np.allclose(steps, np.round(steps), rtol=0, atol=1e-6):
            raise GainFileError(source, f"{where}.{key}",
                                f"half-unit {h} claims rounding the values do not have")
        out[key] = h
    return out
