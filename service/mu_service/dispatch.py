"""A bounded request queue drained by a pool of worker threads.

Transport callbacks only :meth:`Dispatcher.submit` a :class:`Job`; when the queue is
full, ``submit`` returns False and the caller answers OVERLOADED at once.  Workers run
:meth:`Engine.handle` and pass the :class:`Response` to the job's ``respond``.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from dataclasses import dataclass, field
from typing import Callable

from mu_service.engine import Engine, Response

__all__ = ["Job", "Dispatcher"]

log = logging.getLogger("mu_service")


@dataclass
class Job:
    kind: str
    map: str | None
    payload: bytes
    respond: Callable[[Response], None]
    arrived: float = field(default_factory=time.monotonic)


class Dispatcher:
    """``workers`` threads answering the jobs of a queue of ``capacity``.  With ``report``
    (the request queue), the engine's status reports this queue; a lane of its own (the
    status queries') passes False."""

    def __init__(self, engine: Engine, workers: int = 2, capacity: int = 1024, *, name: str = "mu-worker",
                 report: bool = True) -> None:
        if workers < 1 or capacity < 1:
            raise ValueError("need at least one worker and a queue capacity >= 1")
        self.engine = engine
        self.capacity = capacity
        self.n_workers = workers
        self._q: queue.Queue[Job | None] = queue.Queue(maxsize=capacity)
        self._busy = 0
        self._busy_lock = threading.Lock()
        self._threads = [threading.Thread(target=self._work, name=f"{name}-{i}", daemon=True)
                         for i in range(workers)]
        if report:
            engine.queue_info = self.info
        for t in self._threads:
            t.start()

    def info(self) -> tuple[int, int, int, int]:
        return self._q.qsize(), self.capacity, self.n_workers, self._busy

    def submit(self, job: Job) -> bool:
        try:
            self._q.put_nowait(job)
            return True
        except queue.Full:
            return False

    def _work(self) -> None:
        while True:
            job = self._q.get()
            if job is None:
                return
            with self._busy_lock:
                self._busy += 1
            try:
                resp = self.engine.handle(job.kind, job.map, job.payload, job.arrived)
                job.respond(resp)
            except Exception:
                log.exception("worker failed to answer a %s query", job.kind)
            finally:
                with self._busy_lock:
                    self._busy -= 1

    def close(self, timeout: float = 5.0) -> None:
        """Stop after the queued jobs are answered (each gets its reply)."""
        for _ in self._threads:
            self._q.put(None)
        for t in self._threads:
            t.join(timeout=timeout)
