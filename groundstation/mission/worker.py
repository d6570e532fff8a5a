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

import queue
import threading
import time
from typing import Any

from groundstation.mission.brain import Brain
from groundstation.mission.contracts import Job, JobResult, Result

__all__ = ["JobResult", "Worker"]


class Worker:
    """Runs a :class:`~groundstation.mission.brain.Brain`'s jobs on one thread (see the module
    docstring); ``brain`` may be None for an executive that never submits."""

    def __init__(self, name: str = "planner", brain: Brain | None = None) -> None:
        self.brain = brain
        self._jobs: queue.PriorityQueue[tuple[int, int, tuple[Job, Any] | None]] = \
            queue.PriorityQueue()
        self._n = 0
        self.busy_s: dict[str, float] = {}
        self.max_s: dict[str, float] = {}
        self._results: queue.Queue[JobResult] = queue.Queue()
        self._pending = 0
        self._lock = threading.Condition()
        self._thread = threading.Thread(target=self._loop, name=name, daemon=True)
        self._thread.start()

    def submit(self, job: Job, tag: Any = None, urgent: bool = False) -> None:
        """Queue ``job`` (its result comes back from :meth:`poll` with ``tag``)."""
        with self._lock:
            self._pending += 1
            self._n += 1
            n = self._n
        self._jobs.put((0 if urgent else 1, n, (job, tag)))

    def _run(self, job: Job) -> Result:
        if self.brain is None:
            raise RuntimeError(f"a {job.kind} job for a worker without a brain")
        return self.brain.run(job)

    def call(self, job: Job) -> Result:
        """``job``'s result now, after the queued jobs (never concurrently with them)."""
        self.wait_idle()
        return self._run(job)

    @property
    def name(self) -> str:
        return "" if self.brain is None else self.brain.name

    @property
    def pending(self) -> int:
        """Jobs submitted whose results have not been collected yet."""
        with self._lock:
            return self._pending

    def _loop(self) -> None:
        while True:
            _, _, item = self._jobs.get()
            if item is None:
                return
            job, tag = item
            t0 = time.perf_counter()
            try:
                res = JobResult(job, self._run(job), None, tag)
            except BaseException as exc:  # reported to the control loop, which stops the car
                res = JobResult(job, None, exc, tag)
            dt = time.perf_counter() - t0
            self.busy_s[job.kind] = self.busy_s.get(job.kind, 0.0) + dt
            self.max_s[job.kind] = max(self.max_s.get(job.kind, 0.0), dt)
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

    def close(self, wait_s: float = 5.0) -> None:
        """End the thread after the queued jobs, waiting at most ``wait_s`` (a daemon thread:
        one still running does not keep the process alive)."""
        self._jobs.put((2, 0, None))
        self._thread.join(timeout=wait_s)
