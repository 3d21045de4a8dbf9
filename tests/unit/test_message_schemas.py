"""The JSON Schemas shipped in rtctl/configs/schemas are the messages the code sends: one
file per message and per Zenoh batch, each a valid draft 2020-12 schema, every field
described (its unit in its name or its words)."""

from __future__ import annotations

import importlib.util

import jsonschema

from rtctl.config import configs_dir
from rtctl.telemetry import keyspace
from rtctl.telemetry.schema import BATCHES, SCHEMAS

from ..conftest import ROOT


def tool():
    spec = importlib.util.spec_from_file_location("message_schemas",
                                                  ROOT / "tools/message_schemas.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_shipped_files_are_what_the_code_sends():
    shipped = {p.name: p.read_text() for p in (configs_dir() / "schemas").glob("*.json")}
    assert shipped == tool().files(), "run python3 tools/message_schemas.py"


def test_every_zenoh_publication_has_a_shipped_schema_and_every_field_a_description():
    published = {keyspace.SCHEMA_OF[t] for t in keyspace.TOPICS}
    assert published <= set(SCHEMAS) | set(BATCHES)
    for doc in {**SCHEMAS, **BATCHES}.values():
        jsonschema.Draft202012Validator.check_schema(doc)
    for name, doc in SCHEMAS.items():
        assert doc["description"], name
        assert all(f.get("description") for f in doc["properties"].values()), name
