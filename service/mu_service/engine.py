"""The service's logic, free of Zenoh: maps, versions, updates, caching, replies.

:meth:`Engine.handle` is the whole request path as a pure function of
``(kind, map, payload bytes)`` returning a :class:`Response` (``ok`` flag and msgpack
bytes of the reply or of an ``ErrorReply``).  It never raises.  The Zenoh layer
(:mod:`mu_service.server`) only moves bytes in and out.

Consistency rule (documented in docs/protocol.md), "valid now":

* Updates of a map are applied one at a time, in arrival order, by one applier thread
  per map; each is validated completely before anything changes, then persisted (with
  ``--state-dir``) as the map's newest *staged* version.
* A background thread refactors the newest staged version, coalescing the versions
  staged meanwhile into one factorization (``refactorizations`` and
  ``versions_absorbed`` in status).  A version is *installed* (the newest version plans
  see) together with its factor, or once ``ack_wait_ms`` has passed without it (then
  plans that need it wait for it; ``installed_unfactorized`` in status); only then
  are its update and the updates staged with it acknowledged and announced on the
  events key, in order.  So with the default wait, an acknowledged version is one
  whose factor is ready, and no plan waits for a factorization.
* Start and goals are checked on the newest grid.  A plan then climbs the newest cached
  field of its goal(s) that is within the staleness bounds
  (:class:`mu_service.refresh.StalenessBounds`), else a field solved on the newest
  factorized version (waiting for that version's factor only when even it is beyond the
  bounds).  Just before the reply is built, the path is checked against the newest grid:
  a cell blocked there, or a diagonal step its corner rule forbids there, and the plan
  is recomputed on a field of the version that blocked it or newer (waiting for that
  version's factor if need be); so it is when a path cell's cost rose since the field's
  version, and when an older field does not reach the start (then on the newest
  version's field: NO_VALID_PATH comes only from it).  So a path is never handed out
  that is blocked in the newest version at the time of the check.  The reply's
  ``version`` is that newest version (the path is valid in it, and it is >= every
  version acknowledged before the request arrived), and ``field_version`` the version
  of the field the path climbed.  ``fresh: true`` asks for the field of the newest
  version at arrival and waits for it.
* Background refresh (:class:`mu_service.refresh.Refresher`) re-solves cached fields on
  the newest factor, so that plans seldom need to.
* Metrics (``d_min``, ``d_avg``) use the obstacle distances of the newest factorized
  version (computed once per refactorization, off the request path).

Around the engine: :mod:`mu_service.slot` (one map's versions, factor and threads),
:mod:`mu_service.refresh` (staleness bounds and background refresh),
:mod:`mu_service.cache` (the field cache), :mod:`mu_service.fastplan` (cached plans
answered on the callback thread), :mod:`mu_service.responses`.
"""

from __future__ import annotations

import logging
import math
import os
import threading
import time
import traceback
from typing import Any, Callable, Mapping, NamedTuple, Sequence

import numpy as np

from mu_schemas import (
    PROTOCOL_VERSION,
    DecodeError,
    ErrorCode,
    FieldRequest,
    GridRequest,
    InfoRequest,
    PlanRequest,
    StatusRequest,
    ValidateRequest,
    decode,
    is_valid_map_name,
    packb,
)
from mu_schemas import limits
from mu_service import _hot, plantrace, reports
from mu_service.applier import apply_one, budget_details
from mu_service.budget import Budget, baseline_now, build_planner
from mu_service.cache import CacheTimeout, FieldCache, LazyFields, split_capacity
from mu_service.checks import check_cells, footprint_goals, to_cell
from mu_service.fastplan import plan_fast
from mu_service.refresh import CachedField, Refresher, StalenessBounds, StaleWindow, family_of
from mu_service.responses import Response, ServiceError, error_bytes, field_png
from mu_service.slot import MapSlot
from mu_service.stats import Stats
from mu_service.store import StateError, StateStore, set_aside

__all__ = ["Engine", "MapSlot", "Response", "ServiceError", "DEFAULT_DEADLINE_MS", "DEFAULT_ACK_WAIT_MS"]

log = logging.getLogger("mu_service")

DEFAULT_DEADLINE_MS = 5000.0
#: how long an update's acknowledgement waits for its version's factorization by default
DEFAULT_ACK_WAIT_MS = 1000.0
_MAX_REPLAN = 8


def _peek_id(payload: bytes | None) -> Any:
    """Best-effort request id of an undecodable request (for echoing in the error)."""
    if not payload or len(payload) > limits.MAX_PAYLOAD_BYTES:
        return None
    try:
        import msgpack

        obj = msgpack.unpackb(payload, raw=False, strict_map_key=False)
    except Exception:
        return None
    if isinstance(obj, dict):
        rid = obj.get("id")
        if (isinstance(rid, int) and not isinstance(rid, bool) and abs(rid) < 2**63) or (
                isinstance(rid, str) and len(rid) <= limits.MAX_ID_LENGTH):
            return rid
    return None


class _NotCached(Exception):
    """Internal: a cached_only request needs work that may take long."""


class _Solved(NamedTuple):
    """What Engine._solve found for a plan or field request."""

    grid: Any  # the newest grid when the request was checked ...
    version: int  # ... and its version
    planner: Any  # the planner the goals were resolved on (newest factor, or its variant)
    field: Any
    field_version: int
    free: np.ndarray  # the free and move masks of the field's own version (the ascent's)
    moves: np.ndarray
    hit: bool  # no field was solved for this request
    start: tuple[int, int] | None
    solve_ms: float
    family: tuple[Any, ...]  # the field's cache family (map, goals, radius, stencil)


class Engine:
    """All served maps, the field cache and the counters; see the module docstring."""

    def __init__(self, *, cache_mb: float | None = None, state_dir: str | None = None,
                 default_deadline_ms: float = DEFAULT_DEADLINE_MS, instance: str = "local",
                 update_capacity: int = 256, robots: dict[str, float] | None = None,
                 memory_mb: float | None = None, workers: int = 1, baseline_bytes: int | None = None,
                 corners: str | None = None, cost_weight: float | None = None,
                 set_aside_bad_state: bool = False, max_stale_versions: int = 64, max_stale_ms: float | None = None,
                 refresh_cpu: float = 0.75, slow_plan_ms: float = 0.0, background_nice: int = 0,
                 ack_wait_ms: float = DEFAULT_ACK_WAIT_MS, map_stale_ms: Mapping[str, float] | None = None) -> None:
        #: an unusable state file is renamed aside (never deleted) instead of stopping add_map
        self.set_aside_bad_state = set_aside_bad_state
        from mu_service.planner.core import DEFAULT_CORNERS
        from mu_service.planner.costs import DEFAULT_COST_WEIGHT

        #: defaults of maps added without their own corner rule / cost weight
        self.corners = DEFAULT_CORNERS if corners is None else corners
        self.cost_weight = DEFAULT_COST_WEIGHT if cost_weight is None else float(cost_weight)
        #: named robot profiles: name -> radius (metres)
        self.robots: dict[str, float] = dict(robots or {})
        #: per-thread: the current request must not wait or compute (see handle())
        self._cached_only = threading.local()
        self._cached_only.flag = False
        #: the memory budget (mu_service.budget): None = unlimited; ``cache_mb`` None is
        #: the default cache (256 MiB, shrunk to fit a budget), a number an explicit one;
        #: ``baseline_bytes`` the process's own memory (default: its RSS now + a reserve)
        self.budget = Budget(None if memory_mb is None else int(memory_mb * (1 << 20)),
                             baseline_bytes=baseline_now() if baseline_bytes is None else int(baseline_bytes),
                             workers=workers + 1,  # the workers and one more (the refactorer's caller)
                             cache_bytes=None if cache_mb is None else int(cache_mb * (1 << 20)))
        #: one field per map, goal set, radius and stencil: the newest version's
        whole, lazy = split_capacity(self.budget.cache_bytes)
        self.cache = FieldCache(whole, family=family_of)
        #: how far behind the newest version a climbed field may be (``map_stale_ms``:
        #: map name -> its own time bound, before ``max_stale_ms``)
        self.bounds = StalenessBounds(int(max_stale_versions), None if max_stale_ms is None else float(max_stale_ms),
                                      dict(map_stale_ms or {}))
        #: how far behind the fields of recent plans were
        self.staleness = StaleWindow()
        #: how long an update's acknowledgement (and its version's install) may wait for
        #: the version's factorization (0: installed and acknowledged once persisted)
        if not (ack_wait_ms >= 0 and math.isfinite(ack_wait_ms)):
            raise ValueError(f"ack_wait_ms must be a finite number >= 0, got {ack_wait_ms!r}")
        self.ack_wait_ms = float(ack_wait_ms)
        #: the lazily solved fields plans climb (see _solve), within a share of the
        #: fields' memory
        self.lazy_fields = LazyFields(family=family_of, capacity_bytes=lazy)
        #: background re-solving of cached fields (refresh_cpu: share of one core; 0: off)
        self.refresher = Refresher(self, cpu_share=float(refresh_cpu))
        #: the OS priority (nice value, at least the process's own) of the background
        #: threads: the refresh and each map's refactorer (and the helper threads they
        #: start); 0: as the rest
        self.background_nice = int(background_nice)
        self.stats = Stats()
        self.store = StateStore(state_dir) if state_dir else None
        self.default_deadline_ms = float(default_deadline_ms)
        self.instance = instance
        self.maps: dict[str, MapSlot] = {}
        self.started = time.monotonic()
        self.update_capacity = update_capacity
        #: Called with (map name, MapEvent msgpack bytes) after each applied version.
        self.on_event: Callable[[str, bytes], None] | None = None
        #: Returns (depth, capacity, workers, busy) of the request queue.
        self.queue_info: Callable[[], tuple[int, int, int, int]] = lambda: (0, 0, 0, 0)
        #: plans at least ``slow_plan_ms`` slow (arrival to reply) are logged with their
        #: parts (:mod:`mu_service.plantrace`); 0: none
        self.slow_log = plantrace.SlowLog(slow_plan_ms)
        #: Answer simple cached plans by :meth:`_plan_fast` (equal replies, less work).
        self.fast_path = True
        _hot.warm()
        from mu_service.planner import validity

        validity.warm()  # the validate query's kernels, loaded before the first query
        self.refresher.start()

    # ------------------------------------------------------------ lifecycle
    def add_map(self, name: str, grid: Any, *, progress: Callable[[float], None] | None = None,
                planner: Any = None, corners: str | None = None, cost_weight: float | None = None) -> MapSlot:
        """Serve ``grid`` as ``name``, resuming its persisted version (and cost layer);
        factorizes it with the corner rule ``corners`` and ``cost_weight`` (default:
        the engine's)."""
        if not is_valid_map_name(name):
            raise ValueError(f"invalid map name {name!r}")
        if name in self.maps:
            raise ValueError(f"map {name!r} given twice")
        h, w = grid.shape
        if max(h, w) > limits.MAX_GRID_SIDE or h * w > limits.MAX_GRID_CELLS:
            raise ValueError(f"map {name!r} is {h}x{w} cells; grids may have at most {limits.MAX_GRID_SIDE} "
                             f"cells a side and {limits.MAX_GRID_CELLS} cells (mu_schemas.limits)")
        version = 0
        if self.store is not None:
            try:
                saved = self.store.load(name, tuple(grid.shape))
            except StateError as exc:
                if not self.set_aside_bad_state:
                    raise
                moved = set_aside(exc.path)
                log.warning("%s; moved it to %s and starting map %r from its map file at version 0",
                            exc, moved, name)
                saved = None
            if saved is not None:
                grid = grid.with_grid(saved.occupied, saved.cost if saved.has_cost_field else True)
                version = saved.version
            else:
                self.store.save(name, 0, grid.occupied, getattr(grid, "cost", None))
        if planner is None:
            # the budget's estimate and choice come before anything large is allocated
            keep = self.admit([(name, grid)])[name]
            try:
                with self.budget.heavy:
                    # under a budget, any log-domain factor (a maze, a switch) is admitted
                    # first on its exact size (budget.log_guard)
                    planner = build_planner(grid, keep_cells=keep, progress=progress,
                                            corners=self.corners if corners is None else corners,
                                            cost_weight=self.cost_weight if cost_weight is None else cost_weight,
                                            log_guard=self.budget.map_guard(name))
                    # a factor that is not provably exact is checked now, so that a switch
                    # to the log-domain factor happens at load time rather than inside the
                    # first plan query that needs it
                    planner.verify()
            except BaseException:
                self.budget.forget(name)
                raise
            self.budget.factorized(name, planner)
        else:
            self.budget.adopt(name, planner)
        self.resize_caches()  # the default cache grows with the largest map
        slot = MapSlot(self, name, grid, version, planner, self.update_capacity)
        self.maps[name] = slot
        slot.start()
        return slot

    def resize_caches(self) -> None:
        """The field cache and the lazy fields to the fields' memory the budget leaves
        now (:func:`~mu_service.cache.split_capacity`)."""
        whole, lazy = split_capacity(self.budget.cache_bytes)
        self.cache.resize(whole)
        self.lazy_fields.resize(lazy)

    def admit(self, maps: Sequence[tuple[str, Any]]) -> dict[str, int]:
        """Estimate and account maps in the memory budget before factorizing them.

        Returns each map's kept-update threshold (``keep_cells``).  Raises
        :class:`~mu_service.planner.errors.MemoryBudgetExceeded` naming the map, its
        estimate and the budget when one does not fit; nothing is allocated for it.
        Admitting several maps at once (the CLI does) lets them share one choice;
        :meth:`add_map` admits a map that was not admitted before.
        """
        todo = [(n, g) for n, g in maps if n not in self.budget.maps]
        if todo:
            self.budget.admit_grids(todo)
        return {n: self.budget.keep_of(n) for n, _ in maps}

    def _evict_variant(self, asking: MapSlot, key: Any) -> bool:
        """Drop the least recently used footprint variant (``asking``'s first, then
        other maps' whose lock is free); False when there is none to drop."""
        for slot in [asking] + [s for s in self.maps.values() if s is not asking]:
            if slot is not asking and not slot.variant_lock.acquire(blocking=False):
                continue
            try:
                for k in list(slot.variants):
                    if slot is asking and k == key:
                        continue
                    del slot.variants[k]
                    self.budget.drop_variant(slot.name, k)
                    log.info("dropped the %g m %s variant of %r to make room in the memory budget",
                             k[0], k[1], slot.name)
                    return True
            finally:
                if slot is not asking:
                    slot.variant_lock.release()
        return False

    def close(self) -> None:
        self.refresher.stop()
        for slot in self.maps.values():
            slot.stop()

    # --------------------------------------------------------------- entry
    def handle(self, kind: str, map_name: str | None, payload: bytes | None,
               arrived: float | None = None, *, cached_only: bool = False,
               staged: bool = False) -> Response | None:
        """Answer one query (plan, info, field, status, update); never raises.

        With ``cached_only`` (plans only), returns None instead of doing anything
        that could take long: when the goal's field is not cached or the map's
        newest version is not factorized yet.  The server uses it to answer
        cached plans straight from Zenoh's callback thread.  With ``staged`` (info and
        grid only: a replica's signed query), the newest persisted version instead of the
        newest installed one.
        """
        arrived = time.monotonic() if arrived is None else arrived
        if kind == "update":
            return self._update_sync(map_name, payload)
        if cached_only and kind == "plan" and self.fast_path:
            try:
                fast = self._plan_fast(map_name, payload, arrived)
            except Exception:  # a bug in the shortcut must not cost the answer
                log.exception("fast plan path failed; answering on the model path")
                fast = None
            if fast is not None:
                return fast
        try:
            if cached_only:
                self._cached_only.flag = True
            data = self._dispatch(kind, map_name, payload or b"", arrived, staged)
            resp = Response(True, data, "OK")
        except _NotCached:
            return None
        except ServiceError as exc:
            resp = Response(False, error_bytes(exc.code, exc.message, details=exc.details,
                                                req_id=_peek_id(payload), map_name=map_name,
                                                version=exc.version), exc.code.name)
        except Exception as exc:  # a bug: answer UNKNOWN, keep serving
            log.error("internal error on %s %r:\n%s", kind, map_name, traceback.format_exc())
            resp = Response(False, error_bytes(ErrorCode.UNKNOWN, f"internal error: {type(exc).__name__}: {exc}",
                                                req_id=_peek_id(payload), map_name=map_name), "UNKNOWN")
        finally:
            self._cached_only.flag = False
        latency = (time.monotonic() - arrived) * 1e3 if kind == "plan" else None
        self.stats.record(kind, resp.outcome, latency)
        return resp

    def error_response(self, kind: str, code: ErrorCode, message: str, map_name: str | None = None,
                       payload: bytes | None = None) -> Response:
        """An error reply built outside the request path (e.g. OVERLOADED); counted."""
        self.stats.record(kind, code.name)
        return Response(False, error_bytes(code, message, map_name=map_name, req_id=_peek_id(payload)),
                        code.name)

    def submit_update(self, map_name: str | None, payload: bytes | None,
                      respond: Callable[[Response], None] | None) -> bool:
        """Queue an update for its map's applier; False when that queue is full.

        Unknown maps and oversized payloads are answered at once (``respond``).
        """
        try:
            slot = self._slot(map_name)
            if payload is not None and len(payload) > limits.MAX_UPDATE_PAYLOAD_BYTES:
                raise ServiceError(ErrorCode.INVALID_REQUEST,
                                   f"payload of {len(payload)} bytes exceeds the limit of "
                                   f"{limits.MAX_UPDATE_PAYLOAD_BYTES} bytes")
        except ServiceError as exc:
            self.stats.record("update", exc.code.name)
            if respond is not None:
                respond(Response(False, error_bytes(exc.code, exc.message, map_name=map_name,
                                                     details=exc.details), exc.code.name))
            return True
        return slot.submit(payload or b"", respond)

    def _update_sync(self, map_name: str | None, payload: bytes | None) -> Response:
        box: list[Response] = []
        done = threading.Event()

        def respond(r: Response) -> None:
            box.append(r)
            done.set()

        if not self.submit_update(map_name, payload, respond):
            return self.error_response("update", ErrorCode.OVERLOADED,
                                       "the map's update queue is full", map_name)
        done.wait()
        return box[0]

    # ------------------------------------------------------------ requests
    def _slot(self, map_name: str | None) -> MapSlot:
        if map_name is None or not is_valid_map_name(map_name):
            raise ServiceError(ErrorCode.INVALID_REQUEST,
                               f"map name {map_name!r} in the key is not a concrete map name")
        slot = self.maps.get(map_name)
        if slot is None:
            raise ServiceError(ErrorCode.UNKNOWN_MAP, f"unknown map {map_name!r}; served: "
                               f"{sorted(self.maps)}", {"maps": sorted(self.maps)})
        return slot

    def _dispatch(self, kind: str, map_name: str | None, payload: bytes, arrived: float,
                  staged: bool = False) -> bytes:
        try:
            if kind == "status":
                decode(StatusRequest, payload, allow_empty=True)
                return reports.status(self)
            slot = self._slot(map_name)
            if kind == "plan":
                return self._plan(slot, decode(PlanRequest, payload), arrived)
            if kind == "info":
                decode(InfoRequest, payload, allow_empty=True)
                return reports.map_info(self, slot, staged)
            if kind == "field":
                return self._field(slot, decode(FieldRequest, payload), arrived)
            if kind == "validate":
                from mu_service.validation import validate_reply

                req = decode(ValidateRequest, payload, max_bytes=limits.MAX_VALIDATE_PAYLOAD_BYTES,
                             max_array_len=limits.MAX_PATH_POSES)
                return validate_reply(self, slot, req, arrived)
            if kind == "grid":
                decode(GridRequest, payload, allow_empty=True)
                return reports.grid_bytes(slot, staged)
        except DecodeError as exc:
            raise ServiceError(exc.code, exc.message, exc.details) from None
        raise ServiceError(ErrorCode.INVALID_REQUEST, f"unknown request kind {kind!r}")

    def _deadline(self, arrived: float, deadline_ms: float | None) -> float:
        ms = self.default_deadline_ms if deadline_ms is None else deadline_ms
        return arrived + ms / 1e3

    def _radius(self, req: Any) -> float:
        if getattr(req, "robot", None) is not None:
            if req.robot not in self.robots:
                raise ServiceError(ErrorCode.INVALID_REQUEST,
                                   f"unknown robot profile {req.robot!r}; known: {sorted(self.robots)}",
                                   {"robots": sorted(self.robots)})
            return float(self.robots[req.robot])
        return float(getattr(req, "robot_radius", None) or 0.0)

    def _solve(self, slot: MapSlot, req: Any, start_value: Any, arrived: float, deadline: float,
               need: int | None = None, lazy: bool = False) -> "_Solved":
        """Shared by plan and field: the field to climb (see the module docstring).

        ``need``: the oldest acceptable field version (``fresh``, or the newest version
        after a path crossed a cell blocked in it); its factor is waited for.
        ``lazy``: a plan that only climbs the field may get a
        :class:`~mu_service.planner.LazyField` instead of a whole one (see below)."""
        from mu_service.planner import PlannerError

        if req.map is not None and req.map != slot.name:
            raise ServiceError(ErrorCode.INVALID_REQUEST,
                               f"payload names map {req.map!r} but the key names {slot.name!r}")
        if time.monotonic() > deadline:
            raise ServiceError(ErrorCode.TIMEOUT, "the deadline passed while the request was queued")
        with slot.lock:  # one view: the factor is never newer than the grid checked against
            grid, version, planner, rv = slot.grid, slot.version, slot.planner, slot.ready_version
        if getattr(req, "min_version", None) is not None and version < req.min_version:
            raise ServiceError(ErrorCode.STALE_VERSION,
                               f"map {slot.name!r} is at version {version}, older than the required "
                               f"{req.min_version}", {"min_version": req.min_version}, version)
        start = None if start_value is None else to_cell(grid, start_value, req.coords, "start")
        given: dict[tuple[str, tuple[int, int]], Any] = {}
        if req.coords == "world":  # errors name the point as given, in metres
            if start is not None:
                given[("start", start)] = start_value
            for g in req.goal_list():
                given.setdefault(("goal", to_cell(grid, g, req.coords, "goal")), g)
        goals = sorted({to_cell(grid, g, req.coords, "goal") for g in req.goal_list()})
        radius = self._radius(req)
        tol_cells = float(req.tolerance or 0.0) / float(grid.resolution)
        if tol_cells > 0:
            # blocked goals are resolved below; only bounds and the start are checked here
            check_cells(slot.name, grid, version, start, [], req.coords, given)
        else:
            check_cells(slot.name, grid, version, start, goals, req.coords, given)
        fast = getattr(self._cached_only, "flag", False)
        now = time.monotonic()
        if need is not None and rv < need:  # wait for the factor of the version needed
            if fast:
                raise _NotCached()
            planner, rv = slot.wait_ready(need, deadline)
        if rv < version and any(planner.occupied[c] and not grid.occupied[c] for c in goals):
            # a goal blocked in the newest factorized version but free in the newest one
            # (freed since): no field of that factor reaches it; wait for the newest's
            if fast:
                raise _NotCached()
            planner, rv = slot.wait_ready(version, deadline)
        labels = None
        stencil = getattr(req, "stencil", "uniform")
        if fast and (radius > 0 or stencil != "uniform"):
            raise _NotCached()  # variants may need building
        base = planner
        for _older in (True, False):
            if radius > 0 or stencil != "uniform":
                try:
                    planner, labels = slot.variant(radius, base, rv, stencil)
                except PlannerError as exc:  # MEMORY_BUDGET_EXCEEDED above all
                    raise ServiceError(ErrorCode.from_name(exc.code), str(exc), budget_details(exc),
                                       version=rv) from None
            if radius > 0 or tol_cells > 0:
                try:
                    goals = footprint_goals(grid, planner, labels, start, goals, radius, tol_cells, rv)
                except ServiceError:
                    if rv >= version:
                        raise
                    # blocked by the inflation of the factorized version, which may be
                    # older than the newest: only the newest version's may say so
                    base, rv = slot.wait_ready(version, deadline)
                    continue
            break
        family = (slot.name, tuple(goals), radius, stencil)
        self.refresher.demand(family)
        t0 = time.perf_counter()
        cf: CachedField | None = None
        hit = True
        got = self.cache.newest(family)
        if got is not None:
            key, have = got
            fv = key[1]  # type: ignore[index]
            if (need is None or fv >= need) and self.bounds.ok(slot, fv, version, now) \
                    and self.cache.get(key, count=True) is not None:
                cf = have
        if cf is None:
            if fast:
                raise _NotCached()
            if not self.bounds.ok(slot, rv, version, now):
                # even the newest factor is beyond the bounds: wait for the newest version's
                planner, rv = slot.wait_ready(version, deadline)
                if radius > 0 or stencil != "uniform":
                    planner, labels = slot.variant(radius, planner, rv, stencil)
            key, fv = (slot.name, rv, tuple(goals), radius, stencil), rv
            t_field = time.perf_counter()
            if lazy and need is not None and got is not None and len(goals) == 1 and self.refresher.running:
                # the family's cached field is older than this plan may climb (its path
                # was cut, or fresh): the plan climbs this factor's exact field solved
                # only where its path goes (a tenth of the work, the same path), and the
                # refresher re-solves the whole field first (urgent, in the background),
                # for the cache and its certificate.  (Not for a field merely beyond the
                # bounds: every plan of the goal needs the whole field then, one for all.)
                # A lazy field of the family at least as new as the plan needs is climbed
                # as it is (its version may be older than the newest: the path is then
                # checked against the newest version as any older field's is), else
                # one is made on the newest factor.
                entry = self.lazy_fields.newest(family, need, lambda v: self.bounds.ok(slot, v, version, now))
                if entry is not None:
                    lkey, (lf, lfree, lmoves) = entry
                    lfv = lkey[1]  # type: ignore[index]
                else:
                    try:
                        made = self.lazy_fields.get(key, lambda: _lazy_entry(planner, goals[0]))
                    except PlannerError as exc:
                        raise ServiceError(ErrorCode.from_name(exc.code), str(exc), version=rv) from None
                    lf, lfree, lmoves = made if made is not None else (None, None, None)
                    lfv = fv
                if lf is not None:
                    self.refresher.invalid(family)
                    if (trace := plantrace.active()) is not None:
                        trace.field((time.perf_counter() - t_field) * 1e3, solved=True, lazy=True)
                    return _Solved(grid, version, planner, lf, lfv, lfree, lmoves, False, start,
                                   (time.perf_counter() - t0) * 1e3, family)
            try:
                cf, hit = self.cache.get_or_compute(key, lambda: CachedField.solve(planner, goals), deadline,
                                                    join_batch=False)
            except CacheTimeout as exc:
                raise ServiceError(ErrorCode.TIMEOUT, str(exc), version=rv) from None
            except PlannerError as exc:  # MEMORY_BUDGET_EXCEEDED: a switch to the log factor refused
                raise ServiceError(ErrorCode.from_name(exc.code), str(exc), budget_details(exc),
                                   version=rv) from None
            if (trace := plantrace.active()) is not None:
                trace.field((time.perf_counter() - t_field) * 1e3, solved=not hit)
        assert cf is not None
        return _Solved(grid, version, planner, cf.field, fv, cf.free, cf.moves, hit, start,
                       (time.perf_counter() - t0) * 1e3, family)

    def _plan(self, slot: MapSlot, req: PlanRequest, arrived: float) -> bytes:
        trace = plantrace.begin()
        try:
            return self._plan_traced(slot, req, arrived, trace)
        except ServiceError as exc:
            trace.outcome = exc.code.name
            raise
        except _NotCached:
            trace.outcome = ""  # a worker answers it (and logs it if slow)
            raise
        except Exception:  # a bug: handle() answers UNKNOWN
            trace.outcome = "UNKNOWN"
            raise
        finally:
            plantrace.end()
            total_ms = (time.monotonic() - arrived) * 1e3
            if trace.outcome and self.slow_log.slow(total_ms):
                self.slow_log.emit(slot.name, trace.describe(total_ms))

    def _plan_traced(self, slot: MapSlot, req: PlanRequest, arrived: float, trace: plantrace.PlanTrace) -> bytes:
        from mu_service.planner import LazyField
        from mu_service.planner.path import ascend_array, make_plan

        started = time.monotonic()
        trace.queued_ms = (started - arrived) * 1e3
        deadline = self._deadline(arrived, req.deadline_ms)
        if getattr(self._cached_only, "flag", False) and slot.metric_distance() is None:
            raise _NotCached()  # the first obstacle distance: a worker computes it
        need = slot.snapshot()[1] if req.fresh else None
        for _attempt in range(_MAX_REPLAN):
            sv = self._solve(slot, req, req.start, arrived, deadline, need, lazy=not req.smooth)
            field, start = sv.field, sv.start
            assert start is not None
            t1 = time.perf_counter()
            lazy = isinstance(field, LazyField)
            if lazy:
                field.reach(start)
            if not math.isfinite(field.log_mu[start]):
                if sv.field_version < sv.version:
                    need = sv.version  # only the newest version's field may say NO_VALID_PATH
                    trace.retries.append(f"the field of version {sv.field_version} does not reach the start")
                    continue
                goal = str(field.goals[0]) if len(field.goals) == 1 else f"set of {len(field.goals)} cells"
                raise ServiceError(ErrorCode.NO_VALID_PATH, f"start {start} is not connected to the goal {goal}",
                                   version=sv.version)
            cells = field.ascend(sv.moves, start) if lazy else ascend_array(field, sv.moves, start)
            if cells is None:  # excluded by the maximum principle
                raise ServiceError(ErrorCode.NO_VALID_PATH, f"greedy ascent from {start} stalled "
                                   f"(field residual {field.residual:.3g})", version=sv.version)
            # the newest version as the reply is built: the path must be free in it, and
            # the field within the bounds of it (else climb a newer field: next attempt)
            grid, version = slot.snapshot()
            costlier = slot.costlier_since(cells)
            if costlier > sv.field_version:
                # costs rose on the path since its field: climb a field that knows them
                self.refresher.invalid(sv.family)
                need = costlier
                trace.retries.append(f"costs rose on the path in version {costlier}")
                continue
            if slot.path_clear(cells, grid):
                now = time.monotonic()
                if not self.bounds.ok(slot, sv.field_version, version, now):
                    trace.retries.append(f"the field of version {sv.field_version} went beyond the bounds")
                    continue
                distance = slot.metric_distance()
                if distance is None:
                    distance = slot.distance(version, grid)
                plan = make_plan(cells, field, distance)
                solve_ms = sv.solve_ms + (time.perf_counter() - t1) * 1e3
                self.staleness.record(*self.bounds.behind(slot, sv.field_version, version, now))
                trace.version, trace.field_version = version, sv.field_version
                break
            # the field's path crosses a cell blocked since: climb a field of the
            # version that blocked it, or newer
            self.refresher.invalid(sv.family)
            need = max(sv.field_version + 1, slot.blocked_since(cells, grid))
            trace.retries.append(f"the path of the field of version {sv.field_version} is blocked in "
                                 f"version {need}")
        else:
            raise ServiceError(ErrorCode.TIMEOUT, "the map changed under every attempt to plan",
                               version=sv.version)
        queued_ms = (started - arrived) * 1e3
        total_ms = (time.monotonic() - arrived) * 1e3
        world = _world_points(grid, plan.array)
        yaw = _hot.yaws_of(world, req.goal_yaw)
        smooth_world = smooth_yaw = None
        if req.smooth:
            from mu_service.planner.smooth import smooth_path

            pts = smooth_path(field, sv.free, plan.cells, moves=sv.moves)
            smooth_world = [list(grid.cell_to_world(y, x)) for y, x in pts]
            smooth_yaw = _hot.yaws_of(smooth_world, req.goal_yaw)
        cells_out: Any = plan.cells
        if req.packed:  # binaries of little-endian numbers (PlanRequest.packed)
            cells_out = np.asarray(plan.cells, dtype="<i4").reshape(-1, 2).tobytes()
            world = np.asarray(world, dtype="<f8").reshape(-1, 2).tobytes()
            yaw = np.asarray(yaw, dtype="<f8").tobytes()
            if smooth_world is not None:
                smooth_world = np.asarray(smooth_world, dtype="<f8").reshape(-1, 2).tobytes()
                smooth_yaw = np.asarray(smooth_yaw, dtype="<f8").tobytes()
        return packb({
            "protocol": PROTOCOL_VERSION, "map": slot.name, "id": req.id, "version": version,
            "field_version": sv.field_version,
            "cells": cells_out, "world": world, "start": plan.start, "goal": plan.goal,
            "n_steps": int(plan.n_steps), "length": float(plan.length), "d_min": float(plan.d_min),
            "d_avg": float(plan.d_avg), "resolution": float(grid.resolution), "cache_hit": bool(sv.hit and _attempt == 0),
            "timings": {"queued_ms": queued_ms, "solve_ms": solve_ms, "total_ms": total_ms},
            "robot_radius": self._radius(req), "smooth_world": smooth_world, "stencil": req.stencil,
            "yaw": yaw, "smooth_yaw": smooth_yaw,
        })

    def lower_priority(self) -> None:
        """Give the calling thread the background priority (``background_nice``):
        under CPU contention, plans and Zenoh's threads go first.  Linux threads have
        their own nice value, inherited by the threads they start (the refactorization's
        helper); elsewhere, or when the OS refuses, nothing changes."""
        if self.background_nice <= 0 or not hasattr(os, "setpriority"):
            return
        try:
            tid = threading.get_native_id()
            os.setpriority(os.PRIO_PROCESS, tid, max(os.getpriority(os.PRIO_PROCESS, tid),
                                                      min(19, self.background_nice)))
        except OSError as exc:
            log.warning("could not lower the priority of %s: %s", threading.current_thread().name, exc)

    def _plan_fast(self, map_name: str | None, payload: bytes | None, arrived: float) -> Response | None:
        """The reply of a simple plan request whose goal field is cached, or None
        (:func:`mu_service.fastplan.plan_fast`)."""
        return plan_fast(self, map_name, payload, arrived)

    def _field(self, slot: MapSlot, req: FieldRequest, arrived: float) -> bytes:
        started = time.monotonic()
        deadline = self._deadline(arrived, req.deadline_ms)
        grid = slot.grid
        k = req.downsample
        h, w = grid.shape
        oh, ow = -(-h // k), -(-w // k)
        if oh * ow > limits.MAX_FIELD_CELLS:
            raise ServiceError(ErrorCode.INVALID_REQUEST,
                               f"field of {oh}x{ow} cells exceeds {limits.MAX_FIELD_CELLS}; downsample more")
        sv = self._solve(slot, req, None, arrived, deadline)
        field, rv, hit, solve_ms = sv.field, sv.field_version, sv.hit, sv.solve_ms
        sub = np.ascontiguousarray(field.log_mu[::k, ::k])
        if req.format == "f32":
            data = sub.astype("<f4").tobytes()
        else:
            data = field_png(sub)
        return packb({
            "protocol": PROTOCOL_VERSION, "map": slot.name, "id": req.id, "version": rv,
            "goals": list(field.goals), "shape": list(sub.shape), "downsample": k, "format": req.format,
            "data": data, "residual": float(field.residual), "cache_hit": bool(hit),
            "timings": {"queued_ms": (started - arrived) * 1e3, "solve_ms": solve_ms,
                        "total_ms": (time.monotonic() - arrived) * 1e3},
        })

    # ------------------------------------------------------------- updates
    def stage_update(self, slot: MapSlot, payload: bytes) -> tuple[Response, bytes | None]:
        """Validate, persist and stage one update (the slot's applier thread only;
        :func:`mu_service.applier.apply_one`), counting its outcome: its acknowledgement
        and its event (None: none), sent by :meth:`announce` once it is installed."""
        resp, event = apply_one(slot, payload, store=self.store, budget=self.budget,
                                announce=self.on_event is not None)
        self.stats.record("update", resp.outcome)
        return resp, event

    def announce(self, slot: MapSlot, event: bytes | None) -> None:
        """Publish an installed version's event (the applier, before its acknowledgement)."""
        if event is not None and self.on_event is not None:
            try:
                self.on_event(slot.name, event)
            except Exception:
                log.exception("failed to publish the event of %r", slot.name)


def _lazy_entry(planner: Any, goal: tuple[int, int]) -> "tuple[Any, np.ndarray, np.ndarray] | None":
    """``(lazy field of goal, free mask, move mask)`` of ``planner``'s version for
    :class:`~mu_service.cache.LazyFields` (the ascent walks on that version's masks;
    the planner itself is not kept), or None when the factor cannot give one."""
    lf = planner.lazy_field(goal)
    return None if lf is None else (lf, planner.free, planner.moves)


def _world_points(grid: Any, cells: Sequence[tuple[int, int]] | np.ndarray) -> list[tuple[float, float]]:
    """``grid.cell_to_world`` of every cell, vectorized for the common yaw-0 case."""
    ox, oy, yaw = grid.origin
    if yaw != 0.0:
        return [grid.cell_to_world(int(r), int(c)) for r, c in cells]
    arr = np.asarray(cells).reshape(-1, 2)
    res = grid.resolution
    xs = ox + (arr[:, 1] + 0.5) * res
    ys = oy + (grid.occupied.shape[0] - 1 - arr[:, 0] + 0.5) * res
    return list(zip(xs.tolist(), ys.tolist()))

