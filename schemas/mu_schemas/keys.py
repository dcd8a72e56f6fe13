"""The Zenoh key-expression layout of the protocol.

=============================  ===========  ==========================================
key expression                 kind         payload -> reply
=============================  ===========  ==========================================
``mu/maps/{map}/plan``         queryable    PlanRequest -> PlanReply | ErrorReply
``mu/maps/{map}/info``         queryable    (empty) or InfoRequest -> MapInfo | ErrorReply
``mu/maps/{map}/field``        queryable    FieldRequest -> FieldReply | ErrorReply
``mu/maps/{map}/validate``     queryable    ValidateRequest -> ValidateReply | ErrorReply
``mu/maps/{map}/grid``         queryable    (empty) or GridRequest -> MapGrid | ErrorReply
``mu/maps/{map}/update``       queryable    MapUpdate -> UpdateAck | ErrorReply (acknowledged)
``mu/maps/{map}/update``       subscriber   MapUpdate, fire-and-forget ``put``
``mu/maps/{map}/events``       publication  MapEvent, one per applied version
``mu/status``                  queryable    (empty) -> Status
``mu/service/{instance}``      liveliness   one token per running, ready service instance
=============================  ===========  ==========================================

Per-replica keys (scale-out, see docs/protocol.md "Replicas"): every instance also
serves each of its maps under its own Zenoh id, so a client can address one replica.

=========================================  ===========  ===============================
``mu/replicas/{zid}/maps/{map}/plan``      queryable    as ``mu/maps/{map}/plan``
``mu/replicas/{zid}/maps/{map}/info``      queryable    as ``mu/maps/{map}/info``
``mu/replicas/{zid}/maps/{map}/field``     queryable    as ``mu/maps/{map}/field``
``mu/replicas/{zid}/maps/{map}/validate``  queryable    as ``mu/maps/{map}/validate``
``mu/replicas/{zid}/maps/{map}/update``    queryable    MapUpdate -> UpdateAck (the map's
                                                        leader applies; others forward)
``mu/replicas/{zid}/maps/{map}/grid``      queryable    as ``mu/maps/{map}/grid`` (also the
                                                        replicas' authenticated catch-up)
``mu/replicas/{zid}/status``               queryable    (empty) -> Status of that instance
``mu/replicas/{zid}/maps/{map}``           liveliness   one token per served, ready map
=========================================  ===========  ===============================

Map names follow :data:`MAP_NAME_PATTERN`: 1 to 64 characters from ``A-Z a-z 0-9 _ - .``,
starting with a letter or digit.  They contain no ``/``, ``*``, ``$``, ``?`` or ``#``, so
each name is exactly one chunk of a key expression.
"""

from __future__ import annotations

import re

__all__ = [
    "PREFIX",
    "MAP_NAME_PATTERN",
    "KINDS",
    "QUERY_KINDS",
    "STATUS_KEY",
    "SERVICE_LIVELINESS_PREFIX",
    "SERVICE_LIVELINESS_GLOB",
    "is_valid_map_name",
    "validate_map_name",
    "map_key",
    "plan_key",
    "info_key",
    "field_key",
    "grid_key",
    "update_key",
    "validate_key",
    "events_key",
    "liveliness_key",
    "parse_map_key",
    "map_glob",
    "REPLICAS_PREFIX",
    "REPLICA_KINDS",
    "REPLICA_TOKEN_GLOB",
    "replica_key",
    "replica_status_key",
    "replica_token_key",
    "replica_token_glob",
    "parse_replica_token",
]

PREFIX = "mu"
MAP_NAME_PATTERN = r"[A-Za-z0-9][A-Za-z0-9_.\-]{0,63}"
_MAP_NAME_RE = re.compile(MAP_NAME_PATTERN)

#: Per-map key kinds (the last chunk of ``mu/maps/{map}/{kind}``).
KINDS = ("plan", "info", "field", "grid", "update", "events", "validate")
#: The kinds served by queryables.
QUERY_KINDS = ("plan", "info", "field", "grid", "update", "validate")

STATUS_KEY = f"{PREFIX}/status"
SERVICE_LIVELINESS_PREFIX = f"{PREFIX}/service"
SERVICE_LIVELINESS_GLOB = f"{SERVICE_LIVELINESS_PREFIX}/*"

REPLICAS_PREFIX = f"{PREFIX}/replicas"
#: Per-replica query kinds (``mu/replicas/{zid}/maps/{map}/{kind}``).
REPLICA_KINDS = ("plan", "info", "field", "update", "grid", "validate")
#: Every per-map replica liveliness token.
REPLICA_TOKEN_GLOB = f"{REPLICAS_PREFIX}/*/maps/*"


def is_valid_map_name(name: str) -> bool:
    """True when ``name`` follows the map-name grammar."""
    return isinstance(name, str) and _MAP_NAME_RE.fullmatch(name) is not None


def validate_map_name(name: str) -> str:
    """Return ``name`` or raise ``ValueError`` naming the grammar."""
    if not is_valid_map_name(name):
        raise ValueError(
            f"invalid map name {name!r}: expected 1-64 characters of [A-Za-z0-9_.-], "
            "starting with a letter or digit"
        )
    return name


def map_key(name: str, kind: str) -> str:
    """``mu/maps/{name}/{kind}``."""
    if kind not in KINDS:
        raise ValueError(f"unknown key kind {kind!r}; expected one of {KINDS}")
    return f"{PREFIX}/maps/{validate_map_name(name)}/{kind}"


def map_glob(kind: str) -> str:
    """``mu/maps/*/{kind}``: the key expression the service declares for a kind."""
    if kind not in KINDS:
        raise ValueError(f"unknown key kind {kind!r}; expected one of {KINDS}")
    return f"{PREFIX}/maps/*/{kind}"


def plan_key(name: str) -> str:
    return map_key(name, "plan")


def info_key(name: str) -> str:
    return map_key(name, "info")


def field_key(name: str) -> str:
    return map_key(name, "field")


def validate_key(name: str) -> str:
    return map_key(name, "validate")


def grid_key(name: str) -> str:
    return map_key(name, "grid")


def update_key(name: str) -> str:
    return map_key(name, "update")


def events_key(name: str) -> str:
    return map_key(name, "events")


def liveliness_key(instance: str) -> str:
    """``mu/service/{instance}``; ``instance`` is usually the session's Zenoh id."""
    return f"{SERVICE_LIVELINESS_PREFIX}/{_check_instance(instance)}"


def parse_map_key(key: str) -> tuple[str, str] | None:
    """Split ``mu/maps/{map}/{kind}`` into ``(map, kind)``.

    Returns None when ``key`` does not have that shape.  The map chunk is returned as
    is, even when it is not a valid map name (e.g. a glob), so that the caller can
    report it.
    """
    parts = str(key).split("/")
    if len(parts) != 4 or parts[0] != PREFIX or parts[1] != "maps" or parts[3] not in KINDS:
        return None
    return parts[2], parts[3]


def _check_instance(instance: str) -> str:
    if not instance or any(ch in instance for ch in "/*$?#"):
        raise ValueError(f"invalid instance id {instance!r}")
    return instance


def replica_key(instance: str, name: str, kind: str) -> str:
    """``mu/replicas/{instance}/maps/{name}/{kind}``: one replica's own queryable."""
    if kind not in REPLICA_KINDS:
        raise ValueError(f"unknown replica key kind {kind!r}; expected one of {REPLICA_KINDS}")
    return f"{REPLICAS_PREFIX}/{_check_instance(instance)}/maps/{validate_map_name(name)}/{kind}"


def replica_status_key(instance: str) -> str:
    """``mu/replicas/{instance}/status``: the Status of one instance."""
    return f"{REPLICAS_PREFIX}/{_check_instance(instance)}/status"


def replica_token_key(instance: str, name: str) -> str:
    """``mu/replicas/{instance}/maps/{name}``: liveliness of one replica of a map."""
    return f"{REPLICAS_PREFIX}/{_check_instance(instance)}/maps/{validate_map_name(name)}"


def replica_token_glob(name: str) -> str:
    """``mu/replicas/*/maps/{name}``: the tokens of every replica of one map."""
    return f"{REPLICAS_PREFIX}/*/maps/{validate_map_name(name)}"


def parse_replica_token(key: str) -> tuple[str, str] | None:
    """Split ``mu/replicas/{instance}/maps/{map}`` into ``(instance, map)`` (None otherwise)."""
    parts = str(key).split("/")
    if (len(parts) != 5 or parts[0] != PREFIX or parts[1] != "replicas" or parts[3] != "maps"
            or not parts[2] or not is_valid_map_name(parts[4])):
        return None
    return parts[2], parts[4]
