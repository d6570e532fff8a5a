"""The planning worker: one thread that runs the slow work (value functions, path extraction,
discovery decisions) off the control path.

Jobs run in submission order, except that *urgent* jobs (path planning and re-extraction) go
before the queued ordinary ones (samples, decisions), so that a backlog of estimator updates
never delays the path the car is waiting for.

The control loop submits jobs and collects results with :meth:`Worker.poll` on every tick; in
lockstep the driver calls :meth:`Worker.wait_idle` before advancing the virtual clock, so the
clock simply waits for the plan and every run is identical.
"""

from __future__ import annotations

import functools
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

__all__ = ["JobResult", "Worker"]


@dataclass(frozen=True)
class JobResult:
    kind: str
    value: Any
    error: BaseException | None = None
    tag: Any = None


class Worker:
    def __init__(self, name: str = "planner", brain: Any = None) -> None:
        self.brain = brain
        self._jobs: queue.PriorityQueue[tuple[int, int, Any]] = queue.PriorityQueue()
        self._n = 0
        self.busy_s: dict[str, float] = {}
        self.max_s: dict[str, float] = {}
        self._results: queue.Queue[JobResult] = queue.Queue()
        self._pending = 0
        self._lock = threading.Condition()
        self._thread = threading.Thread(target=self._loop, name=name, daemon=True)
        self._thread.start()

    def submit(self, kind: str, fn: Callable[[], Any] | str, args: tuple[Any, ...] = (),
               tag: Any = None, urgent: bool = False) -> None:
        """Queue ``fn()`` (a callable), or ``brain.fn(*args)`` when ``fn`` is a method name."""
        if isinstance(fn, str):
            fn = functools.partial(self._call_brain, fn, args)
        with self._lock:
            self._pending += 1
            self._n += 1
            n = self._n
        self._jobs.put((0 if urgent else 1, n, (kind, fn, tag)))

    def _call_brain(self, method: str, args: tuple[Any, ...]) -> Any:
        return getattr(self.brain, method)(*args)

    def call(self, method: str, *args: Any) -> Any:
        """``brain.method(*args)`` now, after the queued jobs (never concurrently with them)."""
        self.wait_idle()
        return getattr(self.brain, method)(*args)

    @property
    def name(self) -> str:
        return str(getattr(self.brain, "name", ""))

    @property
    def pending(self) -> int:
        """Jobs submitted whose results have not been collected yet."""
        with self._lock:
            return self._pending

    def busy(self, kind: str | None = None) -> bool:
        return self.pending > 0

    def _loop(self) -> None:
        while True:
            _, _, job = self._jobs.get()
            if job is None:
                return
            kind, fn, tag = job
            t0 = time.perf_counter()
            try:
                res = JobResult(kind, fn(), None, tag)
            except BaseException as exc:  # reported to the control loop, which stops the car
                res = JobResult(kind, None, exc, tag)
            dt = time.perf_counter() - t0
            self.busy_s[kind] = self.busy_s.get(kind, 0.0) + dt
            self.max_s[kind] = max(self.max_s.get(kind, 0.0), dt)
            self._results.put(res)
            with self._lock:
                self._lock.notify_all()

    def poll(self) -> list[JobResult]:
        out: list[JobResult] = []
        while True:
            try:
                r = self._results.get_nowait()
            except queue.Empty:
                break
            out.append(r)
        if out:
            with self._lock:
                self._pending -= len(out)
        return out

    def wait_idle(self, timeout: float | None = None) -> bool:
        """Block until every submitted job has finished (results not yet collected count as
        finished); False on timeout."""
        with self._lock:
            return self._lock.wait_for(
                lambda: self._results.qsize() >= self._pending, timeout=timeout)

    def close(self) -> None:
        self._jobs.put((2, 0, None))
        self._thread.join(timeout=5.0)
