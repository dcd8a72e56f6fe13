"""What the engine answers with: a :class:`Response`, or a :class:`ServiceError` that
becomes an ``ErrorReply`` (:func:`error_bytes`)."""

from __future__ import annotations

import io
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from mu_schemas import PROTOCOL_VERSION, ErrorCode, packb

__all__ = ["Response", "ServiceError", "error_bytes", "field_png"]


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


def field_png(sub: np.ndarray) -> bytes:
    """A field reply's ``png`` data: log mu as 8-bit grey (0: unreachable, 1..255 low to high)."""
    from PIL import Image

    finite = np.isfinite(sub)
    img = np.zeros(sub.shape, dtype=np.uint8)
    if finite.any():
        lo, hi = float(sub[finite].min()), float(sub[finite].max())
        span = hi - lo if hi > lo and math.isfinite(hi - lo) else 1.0
        img[finite] = (1 + np.round(254 * (sub[finite] - lo) / span)).astype(np.uint8)
    buf = io.BytesIO()
    Image.fromarray(img, mode="L").save(buf, format="PNG")
    return buf.getvalue()
