"""The mission's slow half: the discovery strategy and the HJ planner behind one small call
interface (:class:`Brain`), run by a worker off the control path.

Two workers run a brain:

- :class:`~groundstation.mission.worker.Worker` (a thread in this process): used in lockstep,
  where the driver waits for it before every tick;
- :class:`ProcessWorker` (a child process with its own interpreter): used in real time, so that
  the estimator's Python work never holds this process's GIL while an ADC packet waits for its
  command. The child builds its own brain from the same files and settings.

Every job and result is a frozen, picklable dataclass of :mod:`~groundstation.mission.contracts`.
"""

from __future__ import annotations

import contextlib
import pickle
import queue
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from groundstation.mission.contracts import (
    DecisionResult,
    EstimateJob,
    EstimateResult,
    ExtractJob,
    ExtractResult,
    FirstJob,
    Job,
    JobResult,
    PlacedSample,
    PlanJob,
    PlanResult,
    RejectJob,
    Result,
    SamplesJob,
    SamplesResult,
    StatsJob,
    StatsResult,
    StopJob,
    XYTheta,
)
from groundstation.planning.discovery.api import Decision, Strategy
from groundstation.planning.discovery.nostall import RepeatGuard, reject
from groundstation.planning.planner import PathPlan, PathPlanner

__all__ = ["Brain", "BrainSpec", "ProcessWorker"]


class Brain:
    """Strategy + planner: :meth:`run` answers the jobs the executive submits (one
    :mod:`~groundstation.mission.contracts` dataclass each)."""

    def __init__(self, strategy: Strategy, planner: PathPlanner | None) -> None:
        self.strategy = strategy
        self.planner = planner
        #: the no-stall rule's check of every decision against the stops so far
        self.guard = RepeatGuard(strategy)
        self._pose: tuple[float, float, float] | None = None   # the pose of the last stop

    @property
    def name(self) -> str:
        return str(self.strategy.name)

    def run(self, job: Job) -> Result:
        """The result of ``job`` (see each job's docstring)."""
        match job:
            case FirstJob(pose=pose):
                return self._decided(self.strategy.first_target(pose))
            case SamplesJob(batch=batch):
                return self.samples(batch)
            case StopJob():
                return self.stop(job)
            case PlanJob(target=target, pose=pose, clearance_min=clearance_min):
                return self.plan(target, pose, clearance_min)
            case RejectJob(point=point, why=why, repeat=repeat):
                return self._decided(self._no_repeat(self.reject(point, why, repeat),
                                                     self._pose))
            case ExtractJob(target=target, pose=pose):
                return ExtractResult(self._planner().extract(self._planner().prepare(target),
                                                             pose))
            case EstimateJob():
                return EstimateResult(self.strategy.estimate())
            case StatsJob():
                return StatsResult(hj_solves=int(self.planner.solves) if self.planner else 0,
                                   hj_solve_s=float(self.planner.solve_s)
                                   if self.planner else 0.0)
        raise TypeError(f"not a mission job: {job!r}")

    def _planner(self) -> PathPlanner:
        if self.planner is None:
            raise RuntimeError("this brain has no planner")
        return self.planner

    def _decided(self, d: Decision) -> DecisionResult:
        return DecisionResult(d, self.strategy.estimate(), self.guard.take_rejected())

    def samples(self, batch: tuple[PlacedSample, ...]) -> SamplesResult:
        """Feed calibrated samples to the strategy. When it answers ``done`` to one of them
        (the Bayesian mode's stopping rule holds mid-leg), the result carries that decision
        and the estimate so that the executive can end the leg there. The rest of the batch
        is still fed (it only refines the estimate)."""
        done = None
        for x, y, u, s, sat, ts in batch:
            d = self.strategy.observe_sample(x, y, u, s, sat, ts)
            if done is None and d is not None and d.done:
                done = d
        return SamplesResult(None if done is None else self._decided(done))

    def stop(self, job: StopJob) -> DecisionResult:
        if job.pose is not None:
            self.strategy.observe_pose(job.pose)
        self.guard.add_stop(job.x, job.y)
        d = self.strategy.observe_stop(job.x, job.y, job.u, job.sigma, job.saturated, job.n)
        pose = job.pose if job.pose is not None else (float(job.x), float(job.y), 0.0)
        self._pose = pose
        return self._decided(self._no_repeat(d, pose))

    def reject(self, point: tuple[float, float], why: str, repeat: bool = False) -> Decision:
        """The strategy's next-best decision after ``point`` was rejected (``nostall.reject``)."""
        return reject(self.strategy, point, why, repeat)

    def _no_repeat(self, d: Decision, pose: tuple[float, float, float] | None) -> Decision:
        """The no-stall rule's repeat check (``RepeatGuard.check``)."""
        return self.guard.check(d, pose)

    def plan(self, target: tuple[float, float], pose: XYTheta | None,
             clearance_min: float) -> PlanResult:
        planner = self._planner()
        prepared = planner.prepare(target)
        if pose is None:
            return PlanResult(target, None, None)
        plan: PathPlan | None = planner.extract(prepared, pose)
        if plan is not None and planner.traps(target, plan):
            return PlanResult(target, None, None)  # it would leave the car stuck there
        back = None
        if plan is None:
            back = planner.backoff(prepared, pose, clearance_min)
        return PlanResult(target, plan, back)


@dataclass(frozen=True)
class BrainSpec:
    """How a child process builds its brain (see :func:`groundstation.mission.station.
    build_brain`)."""

    arena_path: str
    floor_path: str
    cal_path: str
    start: tuple[float, float, float] | None
    settings: Any


def _send(fh: Any, obj: Any) -> None:
    data = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
    fh.write(struct.pack("<Q", len(data)) + data)
    fh.flush()


def _recv(fh: Any) -> Any:
    head = fh.read(8)
    if len(head) < 8:
        raise EOFError
    (n,) = struct.unpack("<Q", head)
    data = fh.read(n)
    if len(data) < n:
        raise EOFError
    return pickle.loads(data)


def serve_with(build: Callable[[BrainSpec], Brain]) -> None:   # pragma: no cover - child
    """The child's loop (see :mod:`groundstation.mission.child`): a spec, then ``(job, tag)``
    pairs on stdin; ``_Reply`` frames on stdout."""
    import os

    fin, fout = sys.stdin.buffer, sys.stdout.buffer
    sys.stdout = sys.stderr     # stray prints must not corrupt the result stream
    with contextlib.suppress(OSError):
        os.nice(10)             # the control loop (and the camera) come first for the CPU
    spec = _recv(fin)
    try:
        brain = build(spec)
    except BaseException as exc:
        _send(fout, _Ready(None, f"{type(exc).__name__}: {exc}"))
        return
    _send(fout, _Ready(brain.name, None))
    while True:
        try:
            item = _recv(fin)
        except EOFError:
            return
        if item is None:
            return
        job, tag = item
        t0 = time.perf_counter()
        value: Result | None
        try:
            value = brain.run(job)
            err = None
        except BaseException as exc:
            value, err = None, f"{type(exc).__name__}: {exc}"
        _send(fout, _Reply(job, value, err, tag, time.perf_counter() - t0))


@dataclass(frozen=True)
class _Ready:
    """The child's first frame: its brain's name, or why it could not build one."""

    name: str | None
    error: str | None


@dataclass(frozen=True)
class _Reply:
    """One job's answer from the child (``job`` None: the child is gone)."""

    job: Job | None
    value: Result | None
    error: str | None
    tag: Any
    dt: float


#: The tag of :meth:`ProcessWorker.call`'s jobs.
_CALL_TAG = "__call__"


class ProcessWorker:
    """A :class:`~groundstation.mission.worker.Worker` whose jobs run in a child process.

    Same interface (``submit``, ``poll``, ``wait_idle``, ``pending``, ``call``, ``close``,
    ``busy_s``, ``max_s``); one stream of jobs: the child is one thread.
    """

    def __init__(self, spec: Any, timeout_s: float = 600.0,
                 module: str = "groundstation.mission.child") -> None:
        """``spec`` is what the child ``module`` builds its brain from (a
        :class:`BrainSpec` for ``groundstation.mission.child``)."""
        self.proc = subprocess.Popen(
            [sys.executable, "-m", module],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE)
        assert self.proc.stdin is not None and self.proc.stdout is not None
        self._out = self.proc.stdin
        self._results: queue.Queue[_Reply | _Ready] = queue.Queue()
        self._pending = 0
        self._lock = threading.Lock()
        self._ready: list[JobResult] = []
        self.busy_s: dict[str, float] = {}
        self.max_s: dict[str, float] = {}
        self._dead = False
        # jobs are pickled and written by a sender thread: a write blocks while the pipe is
        # full (the child busy with a long decision), and that must never be the control loop
        self._tx: queue.Queue[Any] = queue.Queue()
        self._receiver = threading.Thread(target=self._reader, name="brain-rx", daemon=True)
        self._receiver.start()
        self._sender = threading.Thread(target=self._writer, name="brain-tx", daemon=True)
        self._sender.start()
        self._tx.put(spec)
        try:
            first = self._results.get(timeout=timeout_s)
        except queue.Empty:
            self.close()
            raise RuntimeError("the mission's planning process did not start") from None
        if not isinstance(first, _Ready) or first.error is not None:
            self.close()
            why = first.error if isinstance(first, _Ready | _Reply) else first
            raise RuntimeError(f"planning process: {why}")
        self._name = str(first.name)

    @property
    def name(self) -> str:
        return self._name

    def _reader(self) -> None:
        fin = self.proc.stdout
        while True:
            try:
                item = _recv(fin)
            except (EOFError, OSError, ValueError):
                self._results.put(_Reply(None, None, "the planning process ended", None, 0.0))
                return
            self._results.put(item)

    @property
    def pending(self) -> int:
        with self._lock:
            return self._pending

    def _writer(self) -> None:
        """Send queued items in order; ``None`` ends the stream (and closes the child's stdin).
        The only writer of the pipe, so it needs no lock."""
        while True:
            item = self._tx.get()
            try:
                _send(self._out, item)
                if item is None:
                    self._out.close()
                    return
            except (BrokenPipeError, OSError, ValueError):
                if item is None:
                    return
                if isinstance(item, tuple):
                    job, tag = item
                    self._results.put(_Reply(job, None, "the planning process ended", tag, 0.0))

    def submit(self, job: Job, tag: Any = None, urgent: bool = False) -> None:
        """Queue ``job`` in the child; returns at once (the sender thread writes it). One
        stream: the child is one thread; urgent jobs are rare and short."""
        with self._lock:
            self._pending += 1
        self._tx.put((job, tag))

    def _drain(self, timeout: float | None = None) -> None:
        first = True
        while True:
            try:
                if first and timeout is not None:
                    item = self._results.get(timeout=timeout)
                else:
                    item = self._results.get_nowait()
            except queue.Empty:
                return
            first = False
            if not isinstance(item, _Reply):
                continue
            if item.job is None:
                if not self._dead:
                    self._dead = True
                    with self._lock:
                        self._pending += 1      # reported once, as a failed job
                    self._ready.append(JobResult(None, None, RuntimeError(item.error), None))
                continue
            kind = item.job.kind
            self.busy_s[kind] = self.busy_s.get(kind, 0.0) + item.dt
            self.max_s[kind] = max(self.max_s.get(kind, 0.0), item.dt)
            self._ready.append(JobResult(item.job, item.value, None if item.error is None
                                         else RuntimeError(item.error), item.tag))

    def poll(self) -> list[JobResult]:
        self._drain()
        out, self._ready = self._ready, []
        with self._lock:
            self._pending -= len(out)
        return out

    def wait_idle(self, timeout: float | None = None) -> bool:
        deadline = None if timeout is None else time.monotonic() + timeout
        while len(self._ready) < self.pending:
            left = None if deadline is None else deadline - time.monotonic()
            if left is not None and left <= 0:
                return False
            self._drain(timeout=0.05 if left is None else min(0.05, left))
        return True

    def call(self, job: Job, timeout: float = 60.0) -> Result:
        """Run one job now and wait for its result (other results are kept for poll)."""
        self.submit(job, tag=_CALL_TAG)
        deadline = time.monotonic() + timeout
        while True:
            for i, r in enumerate(self._ready):
                if r.tag == _CALL_TAG:
                    self._ready.pop(i)
                    with self._lock:
                        self._pending -= 1
                    if r.error is not None:
                        raise r.error
                    assert r.value is not None
                    return r.value
            if time.monotonic() > deadline:
                raise TimeoutError(f"planning process: {job.kind} took over {timeout} s")
            self._drain(timeout=0.05)

    def close(self, wait_s: float = 5.0) -> None:
        """End the child: it finishes its job in progress and exits; killed after ``wait_s``
        (a short wait when the mission was aborted: its results are no longer wanted)."""
        self._tx.put(None)
        self._sender.join(timeout=wait_s)
        if self._sender.is_alive():  # the child stopped reading: its end makes the write fail
            self.proc.kill()
            self._sender.join(timeout=5.0)
        try:
            self.proc.wait(timeout=wait_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self._receiver.join(timeout=5.0)
        if self.proc.stdout is not None:
            self.proc.stdout.close()
