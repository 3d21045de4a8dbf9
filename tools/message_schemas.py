#!/usr/bin/env python3
"""Writes rtctl/configs/schemas/<name>.json: the JSON Schema of every message rtctl sends
(MCAP channels and Zenoh keys), from `rtctl.telemetry.schema`, for subscribers written in
any language. They ship as package data; tests/unit/test_message_schemas.py checks they are
what the code sends.

    python3 tools/message_schemas.py
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from rtctl.telemetry.schema import BATCHES, SCHEMAS

OUT = Path(__file__).resolve().parent.parent / "rtctl" / "configs" / "schemas"


def files() -> dict[str, str]:
    return {f"{name}.json": json.dumps(doc, indent=2) + "\n"
            for name, doc in {**SCHEMAS, **BATCHES}.items()}


def main() -> int:
    OUT.mkdir(parents=True, exist_ok=True)
    for name, text in files().items():
        (OUT / name).write_text(text)
    print(f"wrote {len(files())} schemas to {OUT}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
