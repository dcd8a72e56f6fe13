"""Payload and per-request limits of the protocol.

The service rejects anything beyond these with ``INVALID_REQUEST`` before allocating
anything proportional to the request.  Clients can use them to validate early.
"""

from __future__ import annotations

__all__ = [
    "MAX_PAYLOAD_BYTES",
    "MAX_UPDATE_PAYLOAD_BYTES",
    "MAX_GOALS",
    "MAX_UPDATE_CELLS",
    "MAX_UPDATE_RECTS",
    "MAX_GRID_CELLS",
    "MAX_GRID_SIDE",
    "MAX_FIELD_CELLS",
    "MAX_DOWNSAMPLE",
    "MAX_ID_LENGTH",
    "MAX_DEADLINE_MS",
    "MAX_EVENT_CELLS",
    "MAX_ROBOT_RADIUS_M",
    "MAX_TOLERANCE_M",
    "MAX_ROBOT_VARIANTS",
    "MAX_PATH_POSES",
    "MAX_VALIDATE_PAYLOAD_BYTES",
    "MAX_VERSION",
    "max_payload_for",
]

#: Largest payload of a plan, info, field or status query (bytes).
MAX_PAYLOAD_BYTES = 64 * 1024
#: Largest payload of a map update, query or publication (bytes).
MAX_UPDATE_PAYLOAD_BYTES = 16 * 1024 * 1024
#: Most goal cells in one plan or field request (a multi-goal field).
MAX_GOALS = 64
#: Most cells in each of ``set_occupied`` and ``set_free`` of one update.
MAX_UPDATE_CELLS = 262_144
#: Most rectangles in one update.
MAX_UPDATE_RECTS = 4_096
#: Largest grid (height * width cells) the service serves or a whole-grid replacement
#: may carry: 8192 x 8192.  Within it, the service's memory budget (``--memory-mb``)
#: decides what fits: a map whose estimated memory exceeds it is refused at load time.
MAX_GRID_CELLS = 8192 * 8192
#: Longest side (height or width, cells) of a grid, e.g. 16384 x 4096.
MAX_GRID_SIDE = 16384
#: Largest field (after downsampling) a field query returns, in cells.
MAX_FIELD_CELLS = 1024 * 1024
#: Largest downsampling factor of a field query.
MAX_DOWNSAMPLE = 64
#: Longest request id string.
MAX_ID_LENGTH = 128
#: Longest deadline a request may ask for (ms); the service default is lower.
MAX_DEADLINE_MS = 60_000.0
#: Most changed cells listed in a MapEvent; beyond it the event is ``truncated``.
MAX_EVENT_CELLS = 65_536
#: Most poses in the path of a validate query.
MAX_PATH_POSES = 65_536
#: Largest payload of a validate query (bytes): a path of MAX_PATH_POSES world points.
MAX_VALIDATE_PAYLOAD_BYTES = 2 * 1024 * 1024

#: Largest robot radius a request may ask for (metres).
MAX_ROBOT_RADIUS_M = 10.0
#: Largest goal tolerance a request may ask for (metres).
MAX_TOLERANCE_M = 10.0
#: Most robot radii (footprint variants, each with its own factorization) kept per map;
#: beyond it the least recently used variant is dropped.
MAX_ROBOT_VARIANTS = 8


#: Largest map version (2**53 - 1: every version is exact in a double, so JSON and
#: JavaScript clients read it unchanged).  An update that would pass it is refused;
#: replica traffic and state files claiming more are rejected.
MAX_VERSION = 2**53 - 1


def max_payload_for(kind: str) -> int:
    """Payload limit (bytes) for a key kind (``plan``, ``update``, ...)."""
    if kind == "update":
        return MAX_UPDATE_PAYLOAD_BYTES
    return MAX_VALIDATE_PAYLOAD_BYTES if kind == "validate" else MAX_PAYLOAD_BYTES
