"""The mission's slow half: the discovery strategy and the HJ planner behind one small call
interface (:class:`Brain`), run by a worker off the control path.

Two workers run a brain:

- :class:`~groundstation.mission.worker.Worker` (a thread in this process): used in lockstep,
  where the driver waits for it before every tick;
- :class:`ProcessWorker` (a child process with its own interpreter): used in real time, so that
  the estimator's Python work never holds this process's GIL while an ADC packet waits for its
  command. The child builds its own brain from the same files and settings.

Every call and result is a plain picklable value: poses as tuples, decisions, estimates and
paths as frozen dataclasses.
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
from dataclasses import dataclass
from typing import Any

from groundstation.mission.worker import JobResult

__all__ = ["Brain", "BrainSpec", "ProcessWorker"]


class Brain:
    """Strategy + planner. Methods are the jobs the executive submits."""

    def __init__(self, strategy: Any, planner: Any) -> None:
        self.strategy = strategy
        self.planner = planner

    @property
    def name(self) -> str:
        return str(getattr(self.strategy, "name", ""))

    def first(self, pose: tuple[float, float, float]) -> tuple[Any, Any]:
        d = self.strategy.first_target(pose)
        return d, self.strategy.estimate()

    def samples(
        self, batch: list[tuple[float, float, float, float, bool, float]]
    ) -> tuple[Any, Any] | None:
        """Feed calibrated samples to the strategy. When it answers ``done`` to one of them
        (the Bayesian mode's stopping rule holds mid-leg), returns ``(that decision, the
        estimate)`` so that the executive can end the leg there; else None. The rest of the
        batch is still fed (it only refines the estimate)."""
        done = None
        for x, y, u, s, sat, ts in batch:
            d = self.strategy.observe_sample(x, y, u, s, sat, ts)
            if done is None and d is not None and d.done:
                done = d
        return None if done is None else (done, self.strategy.estimate())

    def stop(self, x: float, y: float, u: float, sigma: float, saturated: bool, n: int,
             pose: tuple[float, float, float] | None) -> tuple[Any, Any]:
        if pose is not None:
            self.strategy.observe_pose(pose)
        d = self.strategy.observe_stop(x, y, u, sigma, saturated, n)
        return d, self.strategy.estimate()

    def plan(self, target: tuple[float, float], pose: tuple[float, float, float] | None,
             clearance_min: float) -> tuple[Any, Any, tuple[float, float] | None]:
        prepared = self.planner.prepare(target)
        if pose is None:
            return target, None, None
        plan = self.planner.extract(prepared, pose)
        if plan is not None and hasattr(self.planner, "traps") and self.planner.traps(target,
                                                                                   plan):
            return target, None, None    # it would leave the car stuck there: not a target
        back = None
        if plan is None and hasattr(self.planner, "backoff"):
            back = self.planner.backoff(prepared, pose, clearance_min)
        return target, plan, back

    def extract(self, target: tuple[float, float], pose: tuple[float, float, float]) -> Any:
        return self.planner.extract(self.planner.prepare(target), pose)

    def estimate(self) -> Any:
        return self.strategy.estimate()

    def stats(self) -> dict[str, Any]:
        return {"hj_solves": int(getattr(self.planner, "solves", 0)),
                "hj_solve_s": float(getattr(self.planner, "solve_s", 0.0))}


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


def serve() -> None:   # pragma: no cover - runs in the child process
    """The child's loop: a spec, then jobs on stdin; results on stdout (pickled frames)."""
    import os
    import sys

    fin, fout = sys.stdin.buffer, sys.stdout.buffer
    sys.stdout = sys.stderr     # stray prints must not corrupt the result stream
    with contextlib.suppress(OSError):
        os.nice(10)             # the control loop (and the camera) come first for the CPU
    from groundstation.mission.station import build_brain

    spec = _recv(fin)
    try:
        brain = build_brain(spec)
    except BaseException as exc:
        _send(fout, ("__init__", None, f"{type(exc).__name__}: {exc}", None, 0.0))
        return
    _send(fout, ("__init__", brain.name, None, None, 0.0))
    while True:
        try:
            job = _recv(fin)
        except EOFError:
            return
        if job is None:
            return
        kind, method, args, tag = job
        t0 = time.perf_counter()
        try:
            value = getattr(brain, method)(*args)
            err = None
        except BaseException as exc:
            value, err = None, f"{type(exc).__name__}: {exc}"
        _send(fout, (kind, value, err, tag, time.perf_counter() - t0))


class ProcessWorker:
    """A :class:`~groundstation.mission.worker.Worker` whose jobs run in a child process.

    Same interface (``submit``, ``poll``, ``wait_idle``, ``pending``, ``call``, ``close``,
    ``busy_s``, ``max_s``); urgent jobs go to a second queue that the child reads first.
    """

    def __init__(self, spec: BrainSpec, timeout_s: float = 120.0) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-c", "from groundstation.mission.brain import serve; serve()"],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE)
        assert self.proc.stdin is not None and self.proc.stdout is not None
        self._out = self.proc.stdin
        self._results: queue.Queue[Any] = queue.Queue()
        self._pending = 0
        self._lock = threading.Lock()
        self._ready: list[JobResult] = []
        self.busy_s: dict[str, float] = {}
        self.max_s: dict[str, float] = {}
        self.brain: Any = None
        self._dead = False
        # jobs are pickled and written by a sender thread: a write blocks while the pipe is
        # full (the child busy with a long decision), and that must never be the control loop
        self._tx: queue.Queue[Any] = queue.Queue()
        threading.Thread(target=self._reader, name="brain-rx", daemon=True).start()
        self._sender = threading.Thread(target=self._writer, name="brain-tx", daemon=True)
        self._sender.start()
        self._tx.put(spec)
        try:
            _kind, name, err, _, _ = self._results.get(timeout=timeout_s)
        except queue.Empty:
            self.close()
            raise RuntimeError("the mission's planning process did not start") from None
        if err is not None:
            self.close()
            raise RuntimeError(f"planning process: {err}")
        self.name = str(name)

    def _reader(self) -> None:
        fin = self.proc.stdout
        while True:
            try:
                item = _recv(fin)
            except (EOFError, OSError, ValueError):
                self._results.put(("__dead__", None, "the planning process ended", None, 0.0))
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
                kind, tag = (item[0], item[3]) if isinstance(item, tuple) else ("spec", None)
                self._results.put((kind, None, "the planning process ended", tag, 0.0))

    def submit(self, kind: str, method: str, args: tuple[Any, ...] = (), tag: Any = None,
               urgent: bool = False) -> None:
        """Queue ``brain.method(*args)`` in the child; returns at once (the sender thread
        writes it). One stream: the child is one thread; urgent jobs are rare and short."""
        with self._lock:
            self._pending += 1
        self._tx.put((kind, method, args, tag))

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
            kind, value, err, tag, dt = item
            if kind == "__dead__":
                if not self._dead:
                    self._dead = True
                    with self._lock:
                        self._pending += 1      # reported once, as a failed job
                    self._ready.append(JobResult("brain", None, RuntimeError(err), None))
                continue
            self.busy_s[kind] = self.busy_s.get(kind, 0.0) + dt
            self.max_s[kind] = max(self.max_s.get(kind, 0.0), dt)
            self._ready.append(JobResult(kind, value, None if err is None
                                         else RuntimeError(err), tag))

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

    def call(self, method: str, *args: Any, timeout: float = 60.0) -> Any:
        """Run one job now and wait for its result (other results are kept for poll)."""
        self.submit("__call__", method, args)
        deadline = time.monotonic() + timeout
        while True:
            for i, r in enumerate(self._ready):
                if r.kind == "__call__":
                    self._ready.pop(i)
                    with self._lock:
                        self._pending -= 1
                    if r.error is not None:
                        raise r.error
                    return r.value
            if time.monotonic() > deadline:
                raise TimeoutError(f"planning process: {method} took over {timeout} s")
            self._drain(timeout=0.05)

    def close(self) -> None:
        self._tx.put(None)
        self._sender.join(timeout=5.0)
        if self._sender.is_alive():  # the child stopped reading: its end makes the write fail
            self.proc.kill()
            self._sender.join(timeout=5.0)
        try:
            self.proc.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        if self.proc.stdout is not None:
            self.proc.stdout.close()
