"""Export the JSON Schema of every message to ``schemas/*.json``.

Run ``python -m mu_schemas.jsonschema [OUT_DIR]``.  The schemas describe the msgpack
payloads (``bytes`` fields are msgpack ``bin``).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

from pydantic import BaseModel

from . import messages as m
from . import status as st
from .errors import ErrorCode

__all__ = ["MESSAGES", "schema_of", "all_schemas", "export", "main"]

#: File stem -> model, for every message on the wire.
MESSAGES: dict[str, type[BaseModel]] = {
    "plan_request": m.PlanRequest,
    "plan_reply": m.PlanReply,
    "info_request": m.InfoRequest,
    "map_info": m.MapInfo,
    "field_request": m.FieldRequest,
    "field_reply": m.FieldReply,
    "grid_request": m.GridRequest,
    "map_grid": m.MapGrid,
    "map_update": m.MapUpdate,
    "update_ack": m.UpdateAck,
    "map_event": m.MapEvent,
    "validate_request": m.ValidateRequest,
    "validate_reply": m.ValidateReply,
    "status_request": st.StatusRequest,
    "status": st.Status,
    "error_reply": m.ErrorReply,
}


def schema_of(model: type[BaseModel]) -> dict[str, Any]:
    schema = model.model_json_schema(mode="validation")
    schema["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    schema["x-protocol-version"] = m.PROTOCOL_VERSION
    schema["x-encoding"] = "application/msgpack"
    return schema


def all_schemas() -> dict[str, dict[str, Any]]:
    out = {stem: schema_of(model) for stem, model in MESSAGES.items()}
    out["error_codes"] = {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": "ErrorCode",
        "type": "integer",
        "enum": [int(c) for c in ErrorCode],
        "x-names": {c.name: int(c) for c in ErrorCode},
        "x-phrases": {c.name: c.phrase for c in ErrorCode},
    }
    return out


def export(out_dir: str | Path) -> list[Path]:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for stem, schema in all_schemas().items():
        path = out / f"{stem}.json"
        path.write_text(json.dumps(schema, indent=2, sort_keys=True) + "\n", encoding="utf-8")
        written.append(path)
    return written


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    out = Path(args[0]) if args else Path(__file__).resolve().parent.parent
    for path in export(out):
        print(path)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
