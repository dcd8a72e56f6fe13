"""One served map: its versions, its factor, its updates and its threads.

:class:`MapSlot` holds a map's newest installed grid and version (the one plans see),
the newest persisted one (``staged_version``: installed once it is factorized, or once
the engine's ``ack_wait_ms`` has passed), the newest ready factorization (``planner`` at
``ready_version``), the robot-footprint variants, what the valid-now rule needs per
version (install times, the version each blocked cell was blocked in, the obstacle
distance), and two threads: the applier (updates one at a time, in order, through
:meth:`Engine.stage_update <mu_service.engine.Engine.stage_update>`; the updates queued
meanwhile are acknowledged together once their newest version is installed) and the
refactorer (the newest persisted version, coalescing the versions persisted meanwhile).
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections import OrderedDict
from typing import TYPE_CHECKING, Any, Callable, Sequence

import numpy as np

from mu_schemas import ErrorCode, limits, unpackb
from mu_service import plantrace
from mu_service.budget import build_planner
from mu_service.refresh import INSTALL_HISTORY
from mu_service.responses import Response, ServiceError

if TYPE_CHECKING:
    from mu_service.engine import Engine

__all__ = ["MapSlot"]

log = logging.getLogger("mu_service")


class MapSlot:
    """One served map: its newest grid and version, its ready factor, its threads."""

    #: the most updates, and seconds of staging, one batch of the applier takes before
    #: its newest version is factorized and the batch acknowledged
    BATCH_MAX = 64
    BATCH_MAX_S = 0.1

    def __init__(self, engine: "Engine", name: str, grid: Any, version: int, planner: Any,
                 update_capacity: int = 256) -> None:
        self.engine = engine
        self.name = name
        #: the map's corner rule and cost weight (its planners carry them)
        self.corners: str = planner.corners
        self.cost_weight: float = planner.cost_weight
        self.lock = threading.Lock()
        self.cond = threading.Condition(self.lock)
        self.grid = grid
        self.version = version
        #: the newest persisted version and its grid (ahead of ``version`` while its
        #: acknowledgement waits for its factorization)
        self.staged_grid = grid
        self.staged_version = version
        #: the applier's batch being staged: (grid, version) of its newest update (None
        #: between batches); the refactorer sees it once the batch is staged
        self._batch: tuple[Any, int] | None = None
        #: versions installed before their factorization was ready (their
        #: acknowledgement's wait, ``ack_wait_ms``, ran out; or it is 0)
        self.installed_unfactorized = 0
        #: serializes install() (the refactorer installs a version with its factor; the
        #: applier one whose factorization is late; a replica step one it adopts)
        self._install_lock = threading.Lock()
        self.planner = planner
        self.ready_version = version
        self.failed_version = -1
        #: the refactorer's OS thread id, once it runs (its priority: Engine.lower_priority)
        self.refactorer_id: int | None = None
        self.updates_applied = 0
        #: version -> when it was installed (monotonic s), the last INSTALL_HISTORY
        #: versions: how long a field of an older version has been superseded
        self.installed_at: dict[int, float] = {version: time.monotonic()}
        #: refactorizations made, the versions they covered (a burst of updates is
        #: coalesced into one), and the most one covered
        self.refactorizations = 0
        self.versions_absorbed = 0
        self.absorbed_max = 0
        #: held by the refactorer while it factorizes; whoever holds it holds
        #: refactorization back (the versions installed meanwhile are then absorbed
        #: into the next one)
        self.refactor_lock = threading.Lock()
        #: (version, occupancy, obstacle distance) of the newest version whose distance
        #: is known (the metrics of a reply use its version's)
        self._dist: tuple[int, np.ndarray, np.ndarray] | None = None
        #: the distance ``_dist`` replaced (metric_distance() while _dist's version is
        #: not installed yet)
        self._dist_before: np.ndarray | None = None
        self._dist_lock = threading.Lock()
        #: cell -> the version that blocked it, for the cells blocked by updates since
        #: the start (and still blocked): which field knows a blocked path cell
        self.occupied_since: dict[tuple[int, int], int] = {}
        #: the version in which each cell's cost last rose (None until a cost rises):
        #: a path through it climbed a field that did not know
        self.cost_raised_since: np.ndarray | None = None
        #: planner variants: (robot radius (m), stencil) -> (version, planner on the
        #: inflated grid with that stencil, component labels)
        self.variants: "OrderedDict[tuple[float, str], tuple[int, Any, np.ndarray]]" = OrderedDict()
        self.variant_lock = threading.Lock()
        #: (update payload, respond) items; a callable instead of a payload is a replica
        #: sync step (mu_service.replicas), run here so it is ordered with the updates
        self.updates: queue.Queue[tuple[bytes | Callable[[], None], Callable[[Response], None] | None] | None] = \
            queue.Queue(maxsize=update_capacity)
        self._stop = False
        self._threads = [
            threading.Thread(target=self._applier, name=f"mu-apply-{name}", daemon=True),
            threading.Thread(target=self._refactorer, name=f"mu-factor-{name}", daemon=True),
        ]

    # ---------------------------------------------------------------- state
    def start(self) -> None:
        for t in self._threads:
            t.start()

    def stop(self) -> None:
        with self.cond:
            self._stop = True
            self.cond.notify_all()
        try:
            self.updates.put_nowait(None)
        except queue.Full:
            pass
        for t in self._threads:
            if t.is_alive():
                t.join(timeout=5)

    def snapshot(self) -> tuple[Any, int]:
        """(grid, version) of the newest installed version: the one plans see."""
        with self.lock:
            return self.grid, self.version

    def staged_snapshot(self) -> tuple[Any, int]:
        """(grid, version) of the newest persisted version: the one updates apply to
        (the applier's, while it stages a batch)."""
        if self._batch is not None:
            return self._batch
        with self.lock:
            return self.staged_grid, self.staged_version

    def wait_ready(self, version: int, deadline: float) -> tuple[Any, int]:
        """The planner of a version >= ``version``, waiting for it until ``deadline``
        (a wait is recorded in the plan's trace, :mod:`mu_service.plantrace`)."""
        with self.cond:
            if self.ready_version >= version:
                return self.planner, self.ready_version
            t0 = time.perf_counter()
            trace = plantrace.active()
            try:
                return self._wait_ready(version, deadline)
            finally:
                if trace is not None:
                    trace.waited((time.perf_counter() - t0) * 1e3)

    def _wait_ready(self, version: int, deadline: float) -> tuple[Any, int]:
        """:meth:`wait_ready`'s loop (``cond`` held)."""
        while self.ready_version < version:
            if self._stop:
                raise ServiceError(ErrorCode.UNKNOWN, "service is shutting down")
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise ServiceError(
                    ErrorCode.TIMEOUT,
                    f"map {self.name!r} version {version} is still being factorized "
                    f"(ready: {self.ready_version})", version=version)
            self.cond.wait(remaining)
        return self.planner, self.ready_version

    def variant(self, radius_m: float, base: Any, version: int,
                stencil: str = "uniform") -> tuple[Any, np.ndarray]:
        """(planner, component labels) of the grid inflated by ``radius_m``, with
        ``stencil``, at ``version``; built on first use (incrementally from an
        older version when there is one) and kept for at most
        MAX_ROBOT_VARIANTS (radius, stencil) pairs."""
        from mu_service.planner.footprint import components, inflate, radius_to_cells

        key = (radius_m, stencil)
        budget = self.engine.budget
        with self.variant_lock:
            have = self.variants.get(key)
            if have is not None and have[0] == version:
                self.variants.move_to_end(key)
                return have[1], have[2]
            grid = base.grid
            occ = inflate(grid.occupied, radius_to_cells(radius_m, float(grid.resolution)))
            vgrid = grid.with_grid(occ) if hasattr(grid, "with_grid") else occ  # the cost layer stays
            if have is None:
                # admitted on its own estimate, before anything large is allocated;
                # least recently used variants make room (see mu_service.budget)
                keep = budget.admit_variant(self.name, key, budget.estimate(vgrid),
                                            evict=lambda: self.engine._evict_variant(self, key))
            try:
                with budget.heavy:
                    planner = have[1].updated(vgrid) if have is not None else \
                        build_planner(vgrid, keep_cells=keep, stencil=stencil, corners=base.corners,
                                      cost_weight=base.cost_weight, log_guard=budget.variant_guard(self.name, key))
            except BaseException:
                if have is None:
                    budget.drop_variant(self.name, key)
                raise
            finally:
                self.engine.resize_caches()  # variants squeeze a default cache
            budget.variant_built(self.name, key, planner)
            labels = components(planner.free, planner.corners)
            self.variants[key] = (version, planner, labels)
            self.variants.move_to_end(key)
            while len(self.variants) > limits.MAX_ROBOT_VARIANTS:
                budget.drop_variant(self.name, self.variants.popitem(last=False)[0])
            return planner, labels

    def path_clear(self, cells: Sequence[tuple[int, int]] | np.ndarray, grid: Any = None) -> bool:
        """True when no path cell is occupied in ``grid`` (default: the newest installed)
        and every diagonal step is allowed there by the map's corner rule."""
        from mu_service import _hot

        arr = np.ascontiguousarray(np.asarray(cells, dtype=np.int64).reshape(-1, 2))
        occ = np.asarray((self.grid if grid is None else grid).occupied, dtype=np.bool_)
        if occ[arr[:, 0], arr[:, 1]].any():
            return False
        return bool(_hot.diagonals_clear(arr, len(arr), occ, self.corner_rule))

    @property
    def corner_rule(self) -> int:
        """The index in ``operator.CORNER_RULES`` of the map's corner rule."""
        from mu_service.planner.operator import CORNER_RULES

        return CORNER_RULES.index(self.corners)

    def distance(self, version: int, grid: Any) -> np.ndarray:
        """The obstacle distance of ``grid`` (the grid of ``version``), updated from the
        last one computed around the cells that differ."""
        from mu_service.planner.metrics import obstacle_distance, obstacle_distance_updated

        d = self._dist
        if d is not None and d[0] == version:
            return d[2]
        with self._dist_lock:
            d = self._dist
            if d is not None and d[0] == version:
                return d[2]
            occ = np.asarray(grid.occupied, dtype=bool)
            if d is None or d[1].shape != occ.shape:
                dist = obstacle_distance(occ)
            else:
                rows, cols = np.nonzero(d[1] != occ)
                dist = obstacle_distance_updated(d[2], occ, rows, cols) if rows.size else d[2]
            if d is None or version > d[0]:
                self._dist = (version, occ, dist)
                if d is not None:
                    self._dist_before = d[2]
            return dist

    def blocked_since(self, cells: np.ndarray, grid: Any) -> int:
        """The newest version that blocked one of ``cells`` (or a corner cell of one of
        their diagonal steps) of those blocked in ``grid``: a field of that version or
        later avoids them all."""
        arr = np.asarray(cells, dtype=np.int64).reshape(-1, 2)
        if len(arr) > 1:  # and the corner cells of the diagonal steps (the corner rule)
            a, b = arr[:-1], arr[1:]
            diag = (a[:, 0] != b[:, 0]) & (a[:, 1] != b[:, 1])
            arr = np.concatenate([arr, np.stack([b[diag, 0], a[diag, 1]], axis=1),
                                  np.stack([a[diag, 0], b[diag, 1]], axis=1)])
        hit = np.asarray(grid.occupied)[arr[:, 0], arr[:, 1]]
        since = self.occupied_since
        return max((since.get((int(r), int(c)), 0) for r, c in arr[hit]), default=0)

    def costlier_since(self, cells: np.ndarray, m: int | None = None) -> int:
        """The newest version that raised the cost of one of ``cells[:m]`` (0: none did)."""
        since = self.cost_raised_since
        if since is None:
            return 0
        arr = np.asarray(cells, dtype=np.int64).reshape(-1, 2)[:m]
        return int(since[arr[:, 0], arr[:, 1]].max()) if len(arr) else 0

    def distance_of(self, grid: Any, version: int) -> np.ndarray:
        """The obstacle distance of ``grid`` (this slot's ``version``); see :meth:`distance`."""
        return self.distance(version, grid)

    def metric_distance(self) -> np.ndarray | None:
        """The obstacle distance the metrics of replies use: that of the newest
        factorized version (the refactorer computes it before it publishes the factor),
        or None before the first one (the first plan after start computes it)."""
        d = self._dist
        if d is None:
            return None
        # the refactorer computes a version's distance just before installing it: never
        # give out one of a version newer than the installed one
        return d[2] if d[0] <= self.version else self._dist_before

    # -------------------------------------------------------------- updates
    def submit(self, payload: bytes | Callable[[], None], respond: Callable[[Response], None] | None) -> bool:
        try:
            self.updates.put_nowait((payload, respond))
            return True
        except queue.Full:
            return False

    def _applier(self) -> None:
        """Stages the queued updates in order, then installs their newest version once
        it is factorized (at most ``ack_wait_ms`` later) and only then acknowledges and
        announces them: an acknowledged version is one plans can climb at once."""
        while True:
            item = self.updates.get()
            pending: list[tuple[Response, bytes | None, Callable[[Response], None] | None]] = []
            # a batch ends when the queue is empty, or after BATCH_MAX updates or
            # BATCH_MAX_S (a writer that never lets the queue empty still gets its
            # versions installed); with no wait each update is acknowledged at once
            ends = time.monotonic() + self.BATCH_MAX_S
            while item is not None:
                payload, respond = item
                if callable(payload):  # a replica sync step, after the updates before it
                    self._acknowledge(pending)
                    pending = []
                    try:
                        payload()
                    except Exception:
                        log.exception("replica sync step of %r failed", self.name)
                else:
                    resp, event = self.engine.stage_update(self, payload)
                    pending.append((resp, event, respond))
                    if (self.engine.ack_wait_ms <= 0 or len(pending) >= self.BATCH_MAX
                            or time.monotonic() >= ends):
                        break
                try:
                    item = self.updates.get_nowait()
                except queue.Empty:
                    break
            self._acknowledge(pending)
            if item is None:
                return

    def _acknowledge(self, pending: list[tuple[Response, bytes | None, Callable[[Response], None] | None]]) -> None:
        """Install the newest staged version (when its factor is ready, or when the wait
        for it passes ``ack_wait_ms``), then announce and acknowledge ``pending`` in order."""
        self._publish_batch()
        if not pending:
            return
        with self.cond:
            target = self.staged_version
            if self.version < target:
                deadline = time.monotonic() + self.engine.ack_wait_ms / 1e3
                while (self.version < target and self.failed_version < target and not self._stop
                       and (remaining := deadline - time.monotonic()) > 0):
                    self.cond.wait(remaining)
            late = self.version < target
            grid = self.staged_grid
        if late and self.install(grid, target):  # not factorized in time (or it failed):
            with self.cond:                      # plans that need it wait for it
                self.installed_unfactorized += 1
        for resp, event, respond in pending:
            self.engine.announce(self, event)
            if respond is not None:
                try:
                    respond(resp)
                except Exception:  # the transport failed; the update stands
                    log.exception("failed to send an update acknowledgement")
            elif not resp.ok:
                try:
                    reason = str(unpackb(resp.payload).get("message", ""))
                except Exception:
                    reason = ""
                log.warning("published update to %r rejected: %s: %s", self.name, resp.outcome, reason)

    def stage(self, grid: Any, version: int) -> None:
        """Make ``grid`` the newest persisted version (applier thread): the refactorer
        factorizes it once the applier's batch is staged (:meth:`_publish_batch`: the
        batch is one refactorization), and :meth:`_acknowledge` installs it."""
        self._batch = (grid, version)
        with self.cond:
            self.updates_applied += 1
        if self.engine.ack_wait_ms <= 0:  # installed at once: acknowledged once persisted
            self._publish_batch()
            if self.install(grid, version):
                with self.cond:
                    self.installed_unfactorized += 1

    def _publish_batch(self) -> None:
        """The applier's staged batch becomes the newest staged version (the refactorer's)."""
        if self._batch is None:
            return
        with self.cond:
            self.staged_grid, self.staged_version = self._batch
            self._batch = None
            self.cond.notify_all()

    def install(self, grid: Any, version: int, planner: Any = None) -> bool:
        """Make ``grid`` the newest version, noting which cells it blocks since the
        installed one (a version absorbed on the way is never installed: those cells are
        blocked "since" ``version``); with ``planner`` (``version``'s factor), both at
        once.  Not older than the installed version; a version not staged before (a
        replica's) is staged too.  False when a version as new was installed already."""
        with self._install_lock:
            if version <= self.version:
                return False
            self._install(grid, version, planner)
            return True

    def _install(self, grid: Any, version: int, planner: Any) -> None:
        occ = np.asarray(grid.occupied, dtype=bool)
        old = self.grid.occupied
        if occ.shape == old.shape:
            since = self.occupied_since
            for r, c in np.argwhere(occ & ~old).tolist():
                since[(r, c)] = version
            if since:
                for r, c in np.argwhere(old & ~occ).tolist():
                    since.pop((r, c), None)
        cost, before = getattr(grid, "cost", None), getattr(self.grid, "cost", None)
        if cost is not None and self.cost_weight > 0 and np.shape(cost) == occ.shape:
            raised = cost > before if before is not None and np.shape(before) == occ.shape else cost > 0
            if raised.any():
                if self.cost_raised_since is None:
                    self.cost_raised_since = np.zeros(occ.shape, dtype=np.int64)
                self.cost_raised_since[raised] = version
        now = time.monotonic()
        with self.cond:
            previous = self.version
            self.grid = grid
            self.version = version
            if version > self.staged_version:
                self.staged_grid, self.staged_version = grid, version
                self.updates_applied += 1
            if planner is not None:
                self.planner, self.ready_version = planner, version
            for v in range(max(previous + 1, version - INSTALL_HISTORY), version + 1):
                self.installed_at[v] = now  # the versions absorbed on the way became visible now too
            if len(self.installed_at) > INSTALL_HISTORY:
                for v in [v for v in self.installed_at if v < version - INSTALL_HISTORY]:
                    del self.installed_at[v]
            self.cond.notify_all()

    def _refactorer(self) -> None:
        from mu_service.planner import Planner

        self.engine.lower_priority()
        self.refactorer_id = threading.get_native_id()
        while True:
            with self.cond:
                while not self._stop and (self.ready_version >= self.staged_version
                                          or self.failed_version == self.staged_version):
                    self.cond.wait()
                if self._stop:
                    return
            with self.refactor_lock:
                with self.cond:  # the newest version once the lock is ours: a burst is one refactorization
                    if self._stop:
                        return
                    grid, version = self.staged_grid, self.staged_version
                    previous, before = self.planner, self.ready_version
                    if before >= version:
                        continue
                t0 = time.perf_counter()
                try:
                    # incremental: only the fronts touched by the changed cells are
                    # refactorized (Planner.updated); a fresh factorization otherwise.
                    # One at a time under a budget: their transient is reserved once
                    with self.engine.budget.heavy:
                        planner = (previous.updated(grid) if previous is not None
                                   else Planner(grid, corners=self.corners, cost_weight=self.cost_weight,
                                                log_guard=self.engine.budget.map_guard(self.name)))
                    self.engine.budget.factorized(self.name, planner)
                    # the metrics' obstacle distance, once per refactorization, published
                    # with the factor (off the request path; metric_distance() gives it
                    # out once its version is installed)
                    self.distance(version, grid)
                    if version > self.version:
                        # installed with its factor: its plans never wait (the applier
                        # acknowledges it now)
                        self.install(grid, version, planner)
                except Exception:
                    log.exception("refactorization of %r version %d failed", self.name, version)
                    with self.cond:
                        self.failed_version = version
                        self.cond.notify_all()  # the applier installs it without its factor
                    continue
                with self.cond:
                    self.planner = planner
                    self.ready_version = version
                    self.refactorizations += 1
                    self.versions_absorbed += version - before
                    self.absorbed_max = max(self.absorbed_max, version - before)
                    self.cond.notify_all()
            # the cached fields of older versions stay: the newest of each goal is used
            # within the staleness bounds, and replaced by a newer one when solved
            self.engine.refresher.wake()
            # map updates apply to every variant in use (robot radii, stencils)
            for radius, stencil in list(self.variants):
                try:
                    self.variant(radius, planner, version, stencil)
                except Exception:
                    log.exception("refreshing the %g m %s variant of %r failed", radius, stencil, self.name)
            log.info("map %r version %d factorized in %.3fs", self.name, version,
                     time.perf_counter() - t0)
