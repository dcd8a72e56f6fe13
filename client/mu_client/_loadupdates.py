"""The map updates of ``mu-loadtest`` (:mod:`mu_client.loadtest`): obstacles placed
where robots drive, as acknowledged compare-and-set updates whose grids are known
exactly (:class:`Updater`), and the fixed routes of ``--obstacles routes``."""

from __future__ import annotations

import asyncio
import collections
import random
import threading
import time
from typing import Any, Sequence

import numpy as np

from ._async import AsyncPlannerClient
from ._sync import PlannerClient
from .cli import error_name
from .errors import MuError, StaleVersion, TransportError
from .grids import VersionHistory, free_space_hash

__all__ = ["Updater", "ROUTES", "FIRST_PLACED", "fixed_routes", "largest_region"]


class Updater:
    """Adds and removes small obstacles with acknowledged, compare-and-set updates,
    keeping the exact grid of each version; broadcasts each version's changes."""

    def __init__(self, client: PlannerClient, map: str, history: VersionHistory, rate: float,
                 stations: Sequence[tuple[int, int]], size: int, max_obstacles: int, seed: int,
                 inboxes: Sequence[Any], cut_fraction: float = 0.25, pipeline: int = 1,
                 routes: Sequence[Sequence[tuple[int, int]]] | None = None) -> None:
        self.client = client
        #: updates in flight at once (1: each acknowledged before the next is sent)
        self.pipeline = max(1, int(pipeline))
        #: the grid and version once every update sent so far applies (pipelined: ahead
        #: of the history, which holds the acknowledged ones)
        self.expected = history.current().copy()
        self.expected_version = history.latest
        #: recent robots' paths (the workers send one each per progress tick): obstacles
        #: appear next to them, as a robot's sensor would see them, and a share
        #: ``cut_fraction`` on them (cutting a path in use)
        self.paths: collections.deque[Sequence[tuple[int, int]]] = collections.deque(maxlen=32)
        #: fixed routes (``--obstacles routes``): obstacles go on and beside these instead
        #: of the robots' recent paths, the same ones in every run of a seed
        self.routes = [list(r) for r in routes] if routes is not None else None
        self.cut_fraction = cut_fraction
        #: obstacles placed on a recent path / beside one / anywhere (before any path came)
        self.placed = {"cut": 0, "near": 0, "random": 0}
        #: the first obstacles placed (their cells), in order, for the report
        self.first_placed: list[list[tuple[int, int]]] = []
        self._kind = "random"
        self.map = map
        self.history = history
        self.rate = rate
        self.protect = np.zeros(history.shape, dtype=bool)
        for r, c in stations:
            self.protect[r, c] = True
        self.size = size
        self.max_obstacles = max_obstacles
        self.rng = random.Random(seed ^ 0x5EED)
        self.inboxes = list(inboxes)
        self.outstanding: list[list[tuple[int, int]]] = []
        self.applied = 0
        self.failed: dict[str, int] = {}
        self.lost: str | None = None
        self.hash_mismatches = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="mu-loadtest-updater", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()

    def _run(self) -> None:
        if self.pipeline > 1:
            asyncio.run(self._run_pipelined())
            return
        period = 1.0 / self.rate
        next_at = time.monotonic()
        while not self._stop.is_set() and self.lost is None:
            next_at += period
            if self._stop.wait(max(0.0, next_at - time.monotonic())):
                return
            add = (not self.outstanding) or (len(self.outstanding) < self.max_obstacles and self.rng.random() < 0.5)
            if add:
                cells = self._new_obstacle()
                if cells:
                    if self.apply(cells, []):
                        self.outstanding.append(cells)
                        self._placed(self._kind, cells)
            else:
                cells = self.outstanding[0]
                if self.apply([], cells):
                    self.outstanding.pop(0)

    def _grid(self) -> np.ndarray:
        """The grid new obstacles are placed on: once every update sent applies."""
        return self.expected if self.pipeline > 1 else self.history.current()

    async def _run_pipelined(self) -> None:
        """As :meth:`_run`, with up to ``pipeline`` updates in flight: each is sent at its
        tick, compare-and-set on the version the updates before it make (one session, one
        sender: they arrive in order), and recorded in order as they are acknowledged."""
        aclient = AsyncPlannerClient(session=self.client.session, timeout=self.client.timeout)
        inflight: collections.deque[tuple[Any, int, list[tuple[int, int]], list[tuple[int, int]], str, str]] = \
            collections.deque()
        period = 1.0 / self.rate
        next_at = time.monotonic()
        try:
            while not self._stop.is_set() and self.lost is None:
                next_at += period
                await asyncio.sleep(max(0.0, next_at - time.monotonic()))
                await self._harvest(inflight, wait=len(inflight) >= self.pipeline)
                if self._stop.is_set() or self.lost is not None:
                    break
                add = (not self.outstanding) or (len(self.outstanding) < self.max_obstacles and self.rng.random() < 0.5)
                if add:
                    cells = self._new_obstacle()
                    if not cells:
                        continue
                    self.outstanding.append(cells)
                    await self._send(aclient, inflight, cells, [], self._kind)
                else:
                    await self._send(aclient, inflight, [], self.outstanding.pop(0), "")
            while inflight and self.lost is None:
                await self._harvest(inflight, wait=True)
        finally:
            for item in inflight:  # after a failure: let the rest end (their outcome is moot)
                try:
                    await item[0]
                except Exception:
                    pass
            aclient.close()

    async def _send(self, aclient: Any, inflight: Any, occupy: list[tuple[int, int]], free: list[tuple[int, int]],
                    kind: str) -> None:
        base = self.expected_version
        for rc in occupy:
            self.expected[rc] = True
        for rc in free:
            self.expected[rc] = False
        self.expected_version += 1
        task = asyncio.ensure_future(aclient.update_map(self.map, set_occupied=occupy, set_free=free,
                                                        base_version=base))
        inflight.append((task, base, occupy, free, free_space_hash(self.expected), kind))
        await asyncio.sleep(0)  # the task sends now: updates leave in the order they were made

    async def _harvest(self, inflight: Any, wait: bool) -> None:
        """Record the acknowledged updates at the head, in order (waiting for the first
        one with ``wait``); a failed one ends the run's tracking (those after it were
        based on it)."""
        while inflight and (wait or inflight[0][0].done()):
            wait = False
            task, base, occupy, free, expected_hash, kind = inflight[0]
            try:
                ack = await task
            except StaleVersion as exc:
                self.lost = f"another writer changed the map (at version {exc.version}, expected {base})"
                return
            except MuError as exc:
                self._count(error_name(exc))
                self.lost = (f"a pipelined update failed ({error_name(exc)}): the {len(inflight) - 1} sent "
                             "after it were based on it")
                return
            inflight.popleft()
            if ack.version != base + 1:
                self.lost = f"ack of version {ack.version} on top of {base}"
                return
            if ack.free_space_hash != expected_hash:
                self.hash_mismatches += 1
            if kind:
                self._placed(kind, occupy)
            self._record(ack.version, occupy, free)

    def cleanup(self) -> None:
        while self.outstanding and self.lost is None:
            if not self.apply([], self.outstanding[0]):
                return
            self.outstanding.pop(0)

    def _new_obstacle(self) -> list[tuple[int, int]]:
        paths = self.routes if self.routes is not None else list(self.paths)
        if paths:
            cells = self._sensed_obstacle(self.rng.choice(paths))
            if cells:
                return cells
        return self._random_obstacle()

    def _sensed_obstacle(self, path: Sequence[tuple[int, int]]) -> list[tuple[int, int]]:
        """A rectangle on ``path`` (a share ``cut_fraction`` of the time) or 1-3 cells beside
        it, on cells free now and not on a station; [] when none fits after a few tries."""
        cur = self._grid()
        h, w = cur.shape
        rng = self.rng
        on_path = set(path)
        for _ in range(16):
            if len(path) < 3:
                return []
            r, c = path[rng.randrange(1, len(path) - 1)]  # not the path's start or goal
            dr, dc = rng.randint(1, self.size), rng.randint(1, self.size)
            cut = rng.random() < self.cut_fraction
            if cut:  # the rectangle covers the path cell
                r0, c0 = r - rng.randrange(dr), c - rng.randrange(dc)
            else:  # its nearest side 1-3 cells from the path cell
                gap = rng.randint(1, 3)
                side = rng.randrange(4)
                r0 = (r - gap - dr + 1 if side == 0 else r + gap if side == 1 else r - rng.randrange(dr))
                c0 = (c - gap - dc + 1 if side == 2 else c + gap if side == 3 else c - rng.randrange(dc))
            cells = [(rr, cc) for rr in range(max(0, r0), min(h, r0 + dr)) for cc in range(max(0, c0), min(w, c0 + dc))
                     if not cur[rr, cc] and not self.protect[rr, cc]]
            if not cells:
                continue
            if cut and (r, c) not in cells:
                continue
            if not cut and on_path.intersection(cells):
                continue
            self._kind = "cut" if cut else "near"
            return cells
        return []

    def _random_obstacle(self) -> list[tuple[int, int]]:
        cur = self._grid()
        h, w = cur.shape
        free = np.argwhere(~cur & ~self.protect)
        if len(free) == 0:
            return []
        r0, c0 = (int(v) for v in free[self.rng.randrange(len(free))])
        dr, dc = self.rng.randint(1, self.size), self.rng.randint(1, self.size)
        cells = [(r, c) for r in range(r0, min(h, r0 + dr)) for c in range(c0, min(w, c0 + dc))
                 if not cur[r, c] and not self.protect[r, c]]
        self._kind = "random"
        return cells

    def apply(self, occupy: list[tuple[int, int]], free: list[tuple[int, int]]) -> bool:
        """One acknowledged update on top of the latest known version; True if applied."""
        base = self.history.latest
        expected = self.history.current().copy()
        for rc in occupy:
            expected[rc] = True
        for rc in free:
            expected[rc] = False
        expected_hash = free_space_hash(expected)
        try:
            ack = self.client.update_map(self.map, set_occupied=occupy, set_free=free, base_version=base)
        except StaleVersion as exc:
            self.lost = f"another writer changed the map (at version {exc.version}, expected {base})"
            return False
        except TransportError as exc:
            if not exc.sent:
                self._count(error_name(exc))
                return False
            return self._resolve(base, occupy, free, expected_hash, exc)
        except MuError as exc:
            self._count(error_name(exc))
            return False
        if ack.version != base + 1:
            self.lost = f"ack of version {ack.version} on top of {base}"
            return False
        if ack.free_space_hash != expected_hash:
            self.hash_mismatches += 1
        self._record(ack.version, occupy, free)
        return True

    def _resolve(self, base: int, occupy: list[tuple[int, int]], free: list[tuple[int, int]],
                 expected_hash: str, exc: MuError) -> bool:
        """The ack was lost (e.g. the service died): read the map to learn the outcome."""
        self._count(error_name(exc))
        try:
            self.client.wait_for_service(60.0, map=self.map)
            info = self.client.map_info(self.map)
        except MuError as exc2:
            self.lost = f"lost an update's acknowledgement and cannot read the map: {exc2}"
            return False
        if info.version == base + 1 and info.free_space_hash == expected_hash:
            self._record(info.version, occupy, free)
            return True
        if info.version == base and info.free_space_hash == free_space_hash(self.history.current()):
            return False
        self.lost = (f"lost an update's acknowledgement; the map is at version {info.version} "
                     f"(expected {base} or {base + 1})")
        return False

    def _record(self, version: int, occupy: list[tuple[int, int]], free: list[tuple[int, int]]) -> None:
        self.history.apply(version, occupy, free)
        self.applied += 1
        for box in self.inboxes:
            box.put(("delta", version, occupy, free))

    def _count(self, name: str) -> None:
        self.failed[name] = self.failed.get(name, 0) + 1

    def _placed(self, kind: str, cells: list[tuple[int, int]]) -> None:
        self.placed[kind] += 1
        if len(self.first_placed) < FIRST_PLACED:
            self.first_placed.append(list(cells))


#: fixed routes of ``--obstacles routes``
ROUTES = 64
#: obstacles the report lists (their cells, in the order they were placed)
FIRST_PLACED = 16


def fixed_routes(client: PlannerClient, map: str, region: np.ndarray, stations: Sequence[tuple[int, int]],
            seed: int) -> list[list[tuple[int, int]]]:
    """:data:`ROUTES` paths robots drive, for ``--obstacles routes``: plans on the current
    map from cells of ``region`` (half of them stations) to stations, the pairs chosen by
    ``seed`` alone, so that two runs of one seed get the same routes (plans are
    deterministic) and so the same obstacles."""
    rng = random.Random(seed ^ 0x2075)
    pairs = []
    for _ in range(ROUTES):
        goal = stations[rng.randrange(len(stations))]
        start = (stations[rng.randrange(len(stations))] if rng.random() < 0.5
                 else tuple(int(v) for v in region[rng.randrange(len(region))]))
        if start != goal:
            pairs.append((map, start, goal))
    plans = client.plan_many(pairs, return_exceptions=True)
    routes = [list(p.cells) for p in plans if not isinstance(p, BaseException) and len(p.cells) >= 3]
    if not routes:
        raise SystemExit(f"mu-loadtest: none of {len(pairs)} route plans on map {map!r} succeeded")
    return routes


def largest_region(occupied: np.ndarray) -> np.ndarray:
    from scipy import ndimage  # type: ignore[import-untyped, unused-ignore]

    labels, n = ndimage.label(~occupied)
    if n == 0:
        return np.zeros((0, 2), dtype=np.int64)
    sizes = np.bincount(labels.ravel())
    sizes[0] = 0
    return np.argwhere(labels == int(np.argmax(sizes)))
