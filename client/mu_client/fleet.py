"""The fleet helper: many robots on one map over one client session.

:class:`Fleet` keeps each robot's current plan.  It subscribes to the map's events
(``mu/maps/{map}/events``); for each new version it re-plans only the robots whose
current path visits a cell that the version made occupied (or, when the event's cell
lists were truncated, a cell inside its bounding box), and robots whose last attempt
failed (the change may have opened a way).  Re-plans ask for ``min_version`` = that
version, so the new plan accounts for the change.

Where a change only may matter, it asks the service first (``validate``, Nav2's
``IsPathValid``) and re-plans only the robots whose paths are no longer valid: paths
through cells whose cost changed (invalid once a cost reaches ``max_cost``), through the
bounding box of a truncated event, and, after a restart or missed events, every path
(the fleet cannot know which cells changed meanwhile): when a service instance appears
again, or an event does not follow the last version seen, it reads the map's info, and
if the version, the free-space hash or the cost layer differ from what it knew, it
validates every robot's path and re-plans those that fail.

All re-planning happens on one background thread, in version order, with
``plan_many`` (one concurrent burst per version), never on a Zenoh thread.

For each version it processes, the fleet records a :class:`VersionChange`: how many
robots the version affected (their paths became invalid: a newly blocked cell, or the
service's validation said so), which they were, and how many robots without a plan were
retried.
:meth:`Fleet.changes` lists the recent ones, :meth:`Fleet.affected` looks one up, and
``on_version(change)`` is called with each once its re-plans are done.
"""

from __future__ import annotations

import collections
import logging
import queue
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Hashable, Sequence

from mu_schemas import MapEvent

from ._base import XY, Coords, Plan, PlanSpec, path_touches
from ._sync import PlannerClient, Watch
from .errors import MuError, PlanError

__all__ = ["Fleet", "RobotState", "VersionChange"]

log = logging.getLogger("mu_client.fleet")

RobotId = Hashable
ReplanCallback = Callable[[RobotId, "Plan | None", "MuError | None"], None]
VersionCallback = Callable[["VersionChange"], None]


@dataclass
class RobotState:
    """What the fleet knows about one robot."""

    id: RobotId
    position: tuple[float, float]
    goal: tuple[float, float]
    plan: Plan | None = None
    #: The failure of the last attempt (then ``plan`` is None).
    error: MuError | None = None
    #: Newest map version the current plan is known to be clear on.
    valid_version: int = -1
    #: Plans computed for this robot because the map changed (not counting requests).
    replans: int = 0
    #: Every plan computed for this robot.
    plans: int = 0
    #: Bumped by each request of the user; a re-plan from an older generation is dropped.
    generation: int = field(default=0, repr=False)


@dataclass(frozen=True)
class VersionChange:
    """What one map version did to the fleet."""

    version: int
    #: Robots whose current path the version invalidated: it visits a cell the version
    #: made occupied, or the service found it invalid (costs changed on it, a truncated
    #: event, or after a resync).
    affected: int
    #: Robots that had no plan (their last attempt failed) and were retried.
    retried: int
    #: The robots in the fleet when the version was processed.
    robots: int
    #: The ids of the affected robots.
    affected_ids: tuple[RobotId, ...] = ()
    #: True when the fleet re-read the map (restart or missed events) rather than
    #: following an event: every path was validated.
    resync: bool = False


@dataclass(frozen=True)
class _Change:
    version: int
    occupied: frozenset[tuple[int, int]]
    bbox: tuple[int, int, int, int] | None


class Fleet:
    """Plans for many robots on ``map``, kept current as the map changes.

    ``on_replan(robot_id, plan, error)`` is called (on the fleet's thread) after each
    re-plan caused by a map change or a restart, and ``on_version(change)`` (a
    :class:`VersionChange`) once a version's re-plans are done.  Use it as a context
    manager or call :meth:`close`; closing the fleet does not close the client.
    """

    def __init__(self, client: PlannerClient, map: str, *, coords: Coords = "cell",
                 on_replan: ReplanCallback | None = None, timeout: float | None = None,
                 history: int = 1024, max_cost: int = 254, on_version: VersionCallback | None = None) -> None:
        self.client = client
        self.map = map
        self.coords: Coords = coords
        self.on_replan = on_replan
        self.on_version = on_version
        self._changes: collections.deque[VersionChange] = collections.deque(maxlen=history)
        self.timeout = timeout
        #: a path through a cell of this cost or more is re-planned (validate's max_cost)
        self.max_cost = int(max_cost)
        self._lock = threading.RLock()
        self._cond = threading.Condition(self._lock)
        self._robots: dict[RobotId, RobotState] = {}
        self._log: collections.deque[_Change] = collections.deque(maxlen=history)
        self._queue: queue.Queue[tuple[str, Any]] = queue.Queue()
        self._busy = False
        self._closed = False
        #: Counters: events seen, re-plans made, resyncs after restarts or gaps, paths
        #: validated (each a validate query), and of those kept because still valid.
        self.events = 0
        self.replans = 0
        self.resyncs = 0
        self.validations = 0
        self.kept = 0
        info = client.map_info(map, timeout=timeout)
        self._version = info.version
        self._hash = (info.free_space_hash, info.cost_hash)
        self._watches: list[Watch] = [
            client.watch(map, lambda ev: self._queue.put(("event", ev))),
            client.watch_services(lambda inst, alive: self._queue.put(("service", (inst, alive)))),
        ]
        self._thread = threading.Thread(target=self._run, name=f"mu-fleet-{map}", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------ lifecycle
    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
        for w in self._watches:
            w.close()
        self._queue.put(("stop", None))
        self._thread.join(timeout=10)

    def __enter__(self) -> "Fleet":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -------------------------------------------------------------- robots
    @property
    def version(self) -> int:
        """The newest map version the fleet has processed."""
        with self._lock:
            return self._version

    def robots(self) -> dict[RobotId, RobotState]:
        """A snapshot of every robot's state."""
        with self._lock:
            return {rid: _copy(st) for rid, st in self._robots.items()}

    def state(self, robot_id: RobotId) -> RobotState:
        with self._lock:
            return _copy(self._robots[robot_id])

    def plan(self, robot_id: RobotId) -> Plan | None:
        """The robot's current plan (None after a failure)."""
        with self._lock:
            return self._robots[robot_id].plan

    def add(self, robot_id: RobotId, start: XY, goal: XY) -> Plan:
        """Add (or reset) a robot and plan its path now; raises the plan's error (the
        robot stays in the fleet and is retried after the next map change)."""
        return self.set_goal(robot_id, goal, start=start)

    def set_goal(self, robot_id: RobotId, goal: XY, *, start: XY | None = None) -> Plan:
        """Give a robot a new goal (from ``start``, else its last position) and plan it."""
        with self._lock:
            st = self._robots.get(robot_id)
            if st is None:
                if start is None:
                    raise KeyError(f"robot {robot_id!r} is unknown; give its start")
                st = RobotState(robot_id, _pt(start), _pt(goal))
                self._robots[robot_id] = st
            else:
                st.goal = _pt(goal)
                if start is not None:
                    st.position = _pt(start)
            st.generation += 1
            gen, position = st.generation, st.position
        try:
            plan = self.client.plan(self.map, position, _pt(goal), coords=self.coords, timeout=self.timeout)
        except MuError as exc:
            with self._lock:
                if st.generation == gen:
                    st.plan, st.error = None, exc
            raise
        self._install(robot_id, gen, plan, None, replan=False)
        return plan

    def move(self, robot_id: RobotId, position: XY) -> None:
        """Tell the fleet where a robot is now: later re-plans start from there."""
        with self._lock:
            self._robots[robot_id].position = _pt(position)

    def remove(self, robot_id: RobotId) -> None:
        with self._lock:
            self._robots.pop(robot_id, None)

    def changes(self) -> list[VersionChange]:
        """The most recent versions processed (up to ``history``), oldest first."""
        with self._lock:
            return list(self._changes)

    def affected(self, version: int) -> int | None:
        """How many robots ``version`` affected, or None if it is not (or no longer) known."""
        with self._lock:
            for ch in reversed(self._changes):
                if ch.version == version:
                    return ch.affected
        return None

    def wait_version(self, version: int, timeout: float = 10.0) -> bool:
        """Block until the fleet has processed ``version`` and finished re-planning for it."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while self._version < version or self._busy or not self._queue.empty():
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return False
                self._cond.wait(remaining)
            return True

    def wait_idle(self, timeout: float = 10.0) -> bool:
        """Block until every queued event has been processed."""
        return self.wait_version(-1, timeout)

    # ------------------------------------------------------------ internals
    def _install(self, robot_id: RobotId, gen: int, plan: Plan | None, error: MuError | None,
                 *, replan: bool) -> None:
        recheck = False
        with self._lock:
            st = self._robots.get(robot_id)
            if st is None or st.generation != gen:
                return
            st.plan, st.error = plan, error
            st.plans += 1
            if replan:
                st.replans += 1
                self.replans += 1
            if plan is not None:
                st.valid_version = max(plan.version, self._version)
                # changes processed since the version this plan was computed on
                later = [ch for ch in self._log if ch.version > plan.version]
                recheck = any(path_touches(plan.cells, plan.cell_set, ch.occupied, ch.bbox) for ch in later)
        if recheck:
            self._queue.put(("replan", [robot_id]))

    def _run(self) -> None:
        while True:
            kind, arg = self._queue.get()
            with self._cond:
                self._busy = True
            try:
                if kind == "stop":
                    return
                if kind == "event":
                    self._on_event(arg)
                elif kind == "service":
                    if arg[1]:
                        self._resync("service instance %s appeared" % (arg[0],))
                elif kind == "replan":
                    self._replan(list(arg), None)
            except Exception:
                log.exception("fleet %s: failed to process %s", self.map, kind)
            finally:
                with self._cond:
                    self._busy = False
                    self._cond.notify_all()

    def _on_event(self, ev: MapEvent) -> None:
        with self._lock:
            self.events += 1
            if ev.version <= self._version and (ev.free_space_hash, ev.cost_hash) == self._hash:
                return  # already known (e.g. seen through a resync)
            gap = ev.previous_version != self._version
        if gap:
            self._resync(f"event of version {ev.version} does not follow version {self._version}")
            return
        occ = frozenset((int(r), int(c)) for r, c in ev.occupied)
        bbox = tuple(int(v) for v in ev.bbox) if (ev.truncated and ev.bbox is not None) else None
        costly = frozenset((int(r), int(c)) for r, c, _v in ev.costs)
        change = _Change(ev.version, occ, bbox)  # type: ignore[arg-type]
        with self._lock:
            self._log.append(change)
            self._version, self._hash = ev.version, (ev.free_space_hash, ev.cost_hash)
            hit: list[RobotId] = []
            retry: list[RobotId] = []
            doubtful: list[RobotId] = []
            for rid, st in self._robots.items():
                if st.plan is None:
                    retry.append(rid)  # failed before: the change may have opened a way
                elif st.plan.version < ev.version and path_touches(st.plan.cells, st.plan.cell_set, occ):
                    hit.append(rid)  # a path cell became occupied: certainly invalid
                elif st.plan.version < ev.version and (path_touches(st.plan.cells, st.plan.cell_set, costly, bbox)):
                    doubtful.append(rid)  # costs changed on it, or a truncated change: ask
                else:
                    st.valid_version = ev.version
            n = len(self._robots)
        hit += self._invalid(doubtful, ev.version)
        if hit or retry:
            self._replan(hit + retry, ev.version)
        self._record(VersionChange(ev.version, len(hit), len(retry), n, tuple(hit)))

    def _record(self, change: VersionChange) -> None:
        with self._lock:
            self._changes.append(change)
        if self.on_version is not None:
            try:
                self.on_version(change)
            except Exception:
                log.exception("on_version callback failed")

    def _invalid(self, robot_ids: Sequence[RobotId], version: int) -> list[RobotId]:
        """Those of ``robot_ids`` whose current path the service finds invalid now
        (a failed query counts as invalid); marks the others valid at ``version``."""
        out = []
        for rid in robot_ids:
            with self._lock:
                st = self._robots.get(rid)
                plan = st.plan if st is not None else None
            if plan is None:
                continue
            self.validations += 1
            try:
                rep = self.client.validate(plan, max_cost=self.max_cost, timeout=self.timeout)
            except MuError as exc:
                log.info("fleet %s: validating robot %r's path failed (%s): re-planning", self.map, rid, exc)
                out.append(rid)
                continue
            if rep.valid:
                self.kept += 1
                with self._lock:
                    if st is not None and st.plan is plan:
                        st.valid_version = max(st.valid_version, min(version, rep.version))
            else:
                out.append(rid)
        return out

    def _resync(self, why: str) -> None:
        try:
            info = self.client.map_info(self.map, timeout=self.timeout)
        except MuError as exc:
            log.warning("fleet %s: cannot read map info after %s: %s", self.map, why, exc)
            return
        with self._lock:
            same = info.version == self._version and (info.free_space_hash, info.cost_hash) == self._hash
            if same:
                return
            log.info("fleet %s: %s; map now at version %d: validating every robot's path", self.map, why,
                     info.version)
            self.resyncs += 1
            self._version, self._hash = info.version, (info.free_space_hash, info.cost_hash)
            self._log.clear()
            failed = [rid for rid, st in self._robots.items() if st.plan is None]
            planned = [rid for rid, st in self._robots.items() if st.plan is not None]
            n = len(self._robots)
        hit = self._invalid(planned, info.version)
        if failed or hit:
            self._replan(failed + hit, info.version)
        self._record(VersionChange(info.version, len(hit), len(failed), n, tuple(hit), resync=True))

    def _replan(self, robot_ids: Sequence[RobotId], min_version: int | None) -> None:
        with self._lock:
            jobs = []
            for rid in robot_ids:
                st = self._robots.get(rid)
                if st is not None:
                    jobs.append((rid, st.generation, PlanSpec(self.map, st.position, st.goal, coords=self.coords,
                                                              min_version=min_version)))
        if not jobs:
            return
        results = self.client.plan_many([j[2] for j in jobs], timeout=self.timeout, return_exceptions=True)
        for (rid, gen, _spec), res in zip(jobs, results):
            plan = res if isinstance(res, Plan) else None
            err = res if isinstance(res, MuError) else None
            self._install(rid, gen, plan, err, replan=True)
            if self.on_replan is not None:
                try:
                    self.on_replan(rid, plan, err)
                except Exception:
                    log.exception("on_replan callback failed")
            if isinstance(err, PlanError):
                log.info("fleet %s: re-plan of robot %r failed: %s", self.map, rid, err)


def _pt(value: XY) -> tuple[float, float]:
    return (value[0], value[1])


def _copy(st: RobotState) -> RobotState:
    return RobotState(st.id, st.position, st.goal, st.plan, st.error, st.valid_version, st.replans,
                      st.plans, st.generation)
