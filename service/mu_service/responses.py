"""What the engine answers with: a :class:`Response`, or a :class:`ServiceError` that
becomes an ``ErrorReply``."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from mu_schemas import ErrorCode

__all__ = ["Response", "ServiceError"]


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
