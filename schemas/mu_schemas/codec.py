"""The msgpack codec of the protocol.

Every payload is one msgpack map (string keys) whose fields are those of the pydantic
model of its message; byte strings are msgpack ``bin``, tuples are arrays.  Payloads
carry the Zenoh encoding :data:`MSGPACK_ENCODING` (``"application/msgpack"``, a custom
encoding string since Zenoh has no predefined msgpack encoding).
"""

from __future__ import annotations

from typing import Any, TypeVar

import msgpack  # type: ignore[import-untyped]
from pydantic import BaseModel, ValidationError

from .errors import ErrorCode
from .limits import MAX_PAYLOAD_BYTES

__all__ = [
    "MSGPACK_ENCODING",
    "DecodeError",
    "packb",
    "unpackb",
    "encode",
    "decode",
    "zenoh_encoding",
]

#: The Zenoh encoding string of every protocol payload.
MSGPACK_ENCODING = "application/msgpack"

M = TypeVar("M", bound=BaseModel)


class DecodeError(ValueError):
    """A payload could not be decoded into its message; carries the wire code."""

    def __init__(self, message: str, details: dict[str, Any] | None = None,
                 code: ErrorCode = ErrorCode.INVALID_REQUEST) -> None:
        super().__init__(message)
        self.code = code
        self.message = message
        self.details: dict[str, Any] = details or {}


def _no_ext(code: int, data: bytes) -> Any:
    raise DecodeError(f"msgpack extension type {code} is not part of the protocol")


def packb(obj: Any) -> bytes:
    """msgpack-encode plain data (dicts, lists, str, bytes, numbers)."""
    out = msgpack.packb(obj, use_bin_type=True)
    assert isinstance(out, bytes)
    return out


def unpackb(data: bytes, *, max_bytes: int = MAX_PAYLOAD_BYTES, max_array_len: int | None = None) -> Any:
    """msgpack-decode ``data`` with size limits; raises :class:`DecodeError`.

    ``max_array_len`` bounds every array in the payload (msgpack refuses a longer
    one before building it), which caps how many Python objects a payload of
    many tiny arrays can turn into.
    """
    if len(data) > max_bytes:
        raise DecodeError(
            f"payload of {len(data)} bytes exceeds the limit of {max_bytes} bytes",
            {"size": len(data), "limit": max_bytes},
        )
    try:
        extra: dict[str, int] = {} if max_array_len is None else {"max_array_len": int(max_array_len)}
        return msgpack.unpackb(
            data,
            raw=False,
            use_list=True,
            strict_map_key=True,
            ext_hook=_no_ext,
            timestamp=0,
            **extra,
        )
    except DecodeError:
        raise
    except Exception as exc:  # msgpack raises many types: ExtraData, ValueError, ...
        reason = str(exc) or _REASONS.get(type(exc).__name__, "not a valid msgpack object")
        raise DecodeError(f"malformed msgpack: {type(exc).__name__}: {reason}") from None


#: What msgpack's exceptions that carry no message mean.
_REASONS = {
    "FormatError": "a byte that starts no msgpack type (0xc1 is never used)",
    "StackError": "nested deeper than the decoder's limit",
}


def _format_validation(exc: ValidationError) -> tuple[str, dict[str, Any]]:
    errors = exc.errors(include_url=False, include_input=False, include_context=False)
    parts = []
    for err in errors[:5]:
        loc = ".".join(str(p) for p in err.get("loc", ())) or "(message)"
        parts.append(f"{loc}: {err.get('msg', 'invalid')}")
    more = f" (+{len(errors) - 5} more)" if len(errors) > 5 else ""
    details = {
        "errors": [
            {"loc": [str(p) for p in e.get("loc", ())], "msg": str(e.get("msg", ""))}
            for e in errors[:20]
        ]
    }
    return "; ".join(parts) + more, details


def decode(model: type[M], data: bytes | None, *, max_bytes: int = MAX_PAYLOAD_BYTES,
           allow_empty: bool = False, max_array_len: int | None = None) -> M:
    """Decode and validate a payload into ``model``; raises :class:`DecodeError`.

    With ``allow_empty``, an empty payload decodes to the model's defaults.
    """
    if not data:
        if allow_empty:
            return model()
        raise DecodeError(f"empty payload; expected a msgpack map for {model.__name__}")
    obj = unpackb(data, max_bytes=max_bytes, max_array_len=max_array_len)
    if not isinstance(obj, dict):
        raise DecodeError(f"expected a msgpack map for {model.__name__}, got {type(obj).__name__}")
    try:
        return model.model_validate(obj)
    except ValidationError as exc:
        text, details = _format_validation(exc)
        raise DecodeError(f"invalid {model.__name__}: {text}", details) from None
    except (ValueError, TypeError, OverflowError) as exc:
        raise DecodeError(f"invalid {model.__name__}: {exc}") from None


def encode(message: BaseModel) -> bytes:
    """msgpack-encode a message (bytes stay bytes; enums become ints)."""
    return packb(message.model_dump(mode="python"))


def zenoh_encoding() -> Any:
    """``zenoh.Encoding(MSGPACK_ENCODING)`` (imports zenoh lazily)."""
    import zenoh

    return zenoh.Encoding(MSGPACK_ENCODING)
