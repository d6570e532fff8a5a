"""The planning worker: one thread that runs the slow work (value functions, path extraction,
discovery decisions) off the control path, in submission order.

The control loop submits jobs and collects results with :meth:`Worker.poll` on every tick; in
lockstep the driver calls :meth:`Worker.wait_idle` before advancing the virtual clock, so the
clock simply waits for the plan and every run is identical.
"""

from __future__ import annotations

import queue
import threading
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
    def __init__(self, name: str = "planner") -> None:
        self._jobs: queue.Queue[tuple[str, Callable[[], Any], Any] | None] = queue.Queue()
        self._results: queue.Queue[JobResult] = queue.Queue()
        self._pending = 0
        self._lock = threading.Condition()
        self._thread = threading.Thread(target=self._loop, name=name, daemon=True)
        self._thread.start()

    def submit(self, kind: str, fn: Callable[[], Any], tag: Any = None) -> None:
        with self._lock:
            self._pending += 1
        self._jobs.put((kind, fn, tag))

    @property
    def pending(self) -> int:
        """Jobs submitted whose results have not been collected yet."""
        with self._lock:
            return self._pending

    def busy(self, kind: str | None = None) -> bool:
        return self.pending > 0

    def _loop(self) -> None:
        while True:
            job = self._jobs.get()
            if job is None:
                return
            kind, fn, tag = job
            try:
                res = JobResult(kind, fn(), None, tag)
            except BaseException as exc:  # reported to the control loop, which stops the car
                res = JobResult(kind, None, exc, tag)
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
        self._jobs.put(None)
        self._thread.join(timeout=5.0)
