"""The ``mu/status`` reply and its parts: maps, field cache, queue, latency, memory
budget and the fields' freshness (split from :mod:`mu_schemas.messages`, whose
conventions they follow: a newer service's extra fields are ignored, and fields a
newer service added have defaults for older ones)."""

from __future__ import annotations

from .messages import MapMemory, Message, Reply, ReplyPart

__all__ = ["StatusRequest", "MapStatus", "CacheStatus", "QueueStatus", "LatencyStatus", "MemoryStatus",
           "StalenessStatus", "FreshnessStatus", "Status"]


class StatusRequest(Message):
    """Optional payload of a ``mu/status`` query."""


class MapStatus(ReplyPart):
    name: str
    version: int
    ready_version: int
    height: int
    width: int
    n_free: int
    factor_seconds: float
    factor_bytes: int
    #: Updates applied since start: each counted once, when it is persisted (staged),
    #: which may be before its version's factorization and install.
    updates_applied: int
    memory: MapMemory | None = None
    #: Refactorizations made since start, the versions they covered (a burst of updates
    #: is coalesced into one), and the most versions one covered.
    refactorizations: int = 0
    versions_absorbed: int = 0
    absorbed_max: int = 0
    #: The newest persisted version: ahead of ``version`` while its acknowledgement
    #: waits for its factorization (None from services that predate it).
    staged_version: int | None = None
    #: Versions installed before their factorization was ready (``--ack-wait-ms``
    #: passed, or is 0): plans that needed one waited for its factor.
    installed_unfactorized: int = 0
    #: This map's staleness time bound in milliseconds (``freshness``); None from
    #: services that predate per-map bounds.
    max_stale_ms: float | None = None


class CacheStatus(ReplyPart):
    entries: int
    bytes: int
    capacity_bytes: int
    hits: int
    misses: int
    #: Requests that waited for an identical in-flight computation (single flight).
    coalesced: int
    #: Fields actually solved.
    computed: int
    evictions: int
    hit_rate: float
    #: The lazy fields kept for the plans that climb them (a goal's field solved only
    #: along its paths), their memory and its bound, and those dropped to keep it.
    #: Whole fields (``bytes`` within ``capacity_bytes``) and lazy fields together
    #: stay within the budget's ``memory.cache_bytes``.  0 from services that predate them.
    lazy_entries: int = 0
    lazy_bytes: int = 0
    lazy_capacity_bytes: int = 0
    lazy_evictions: int = 0


class QueueStatus(ReplyPart):
    depth: int
    capacity: int
    workers: int
    busy: int


class LatencyStatus(ReplyPart):
    """Service-side latency (arrival to reply) over the most recent requests, ms."""

    count: int
    p50: float
    p90: float
    p99: float
    max: float


class MemoryStatus(ReplyPart):
    """The service's memory budget and what it holds (``--memory-mb``)."""

    #: The budget; None: unlimited (nothing is refused; the accounting still runs).
    limit_bytes: int | None
    #: The process itself when the service started (Python, libraries, Zenoh reserve).
    baseline_bytes: int
    #: Everything accounted: baseline, maps, variants, solves, the largest transient, cache.
    committed_bytes: int
    #: ``limit_bytes - committed_bytes`` (None when unlimited).
    available_bytes: int | None
    #: The fields' memory within the budget: the cached whole fields
    #: (``cache.capacity_bytes``) and the lazy fields (``cache.lazy_capacity_bytes``).
    cache_bytes: int
    #: Reserved for the largest factorization or update (they run one at a time).
    transient_bytes: int
    #: The process's resident set now and its peak (VmRSS, VmHWM).
    rss_bytes: int
    peak_rss_bytes: int
    #: Maps and variants refused with MEMORY_BUDGET_EXCEEDED so far.
    refused: int
class StalenessStatus(ReplyPart):
    """p50 / p99 / max over the most recent plans."""

    p50: float
    p99: float
    max: float


class FreshnessStatus(ReplyPart):
    """How old the fields that plans climb may be and are (valid-now consistency)."""

    #: The bounds: a field at most this many versions behind the map's newest, and
    #: superseded at most this long ago, may be climbed (else a newer one is solved).
    #: With ``max_stale_ms_by_size``, each map's time bound is by its size
    #: (``maps[].max_stale_ms``: 5 s per 200,000 free cells, 5-60 s) and
    #: ``max_stale_ms`` is the largest of them; else ``--max-stale-ms``, every map's.
    max_stale_versions: int
    max_stale_ms: float
    #: False from services that predate bounds by size.
    max_stale_ms_by_size: bool = False
    #: How long an update's acknowledgement waits for its version's factorization
    #: (``--ack-wait-ms``; 0: none; None from services that predate it).
    ack_wait_ms: float | None = None
    #: Background refresh: the share of one core it may use (0: off), fields it
    #: solved (of which after a path crossed a newly blocked cell), their CPU time,
    #: cached fields older than their map's newest factorized version, and those
    #: marked for refresh first.
    cpu_share: float
    refreshed: int
    urgent_refreshed: int
    cpu_seconds: float
    pending: int
    urgent_pending: int
    #: Plans since start, and those that climbed an older version's field.
    plans: int
    stale_plans: int
    #: How far behind the map's newest version the climbed fields were, over the most
    #: recent 8192 plans: versions, and milliseconds since they were superseded.
    versions_behind: StalenessStatus
    ms_behind: StalenessStatus
    #: Plans that climbed a field solved for them only along their path (the newest
    #: factor's field of a goal whose cached field was too old or cut by an update);
    #: 0 from services that predate it.
    lazy_plans: int = 0


class Status(Reply):
    """The answer to a ``mu/status`` query."""

    instance: str
    uptime_s: float
    maps: list[MapStatus]
    cache: CacheStatus
    queue: QueueStatus
    #: Requests by kind then outcome: ``{"plan": {"OK": 10, "NO_VALID_PATH": 1}, ...}``.
    requests: dict[str, dict[str, int]]
    latency_ms: LatencyStatus
    memory: MemoryStatus | None = None
    #: None from services that predate it.
    freshness: FreshnessStatus | None = None
