"""What the engine answers with: a :class:`Response`, or a :class:`ServiceError` that
becomes an ``ErrorReply`` (:func:`error_bytes`)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from mu_schemas import PROTOCOL_VERSION, ErrorCode, packb

__all__ = ["Response", "ServiceError", "error_bytes"]


@dataclass(frozen=True)
class Response:
    ok: bool
    payload: bytes
    outcome: str = "OK"


class ServiceError(Exception):
    def __init__(self, code: ErrorCode, message: str, details: dict[str, Any] | None = None,
                 version: int | None = None) -> None:
        super().__init__(message)
        self.code = code
        self.message = message
        self.details = details or {}
        self.version = version


def error_bytes(code: ErrorCode, message: str, *, details: dict[str, Any] | None = None,
                req_id: Any = None, map_name: str | None = None, version: int | None = None) -> bytes:
    """An ``ErrorReply``'s bytes; details msgpack cannot carry are dropped."""
    doc = {
        "protocol": PROTOCOL_VERSION, "code": int(code), "name": code.name, "message": message,
        "details": details or {}, "id": req_id, "map": map_name, "version": version,
    }
    try:
        return packb(doc)
    except (OverflowError, TypeError, ValueError):  # details msgpack cannot carry: drop them
        doc["details"] = {}
        return packb(doc)
