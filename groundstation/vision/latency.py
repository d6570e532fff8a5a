"""Camera latency measured from the camera itself: command a start and a stop, watch when the
car is *seen* to move and to stop, compare with when it was commanded.

The car's displacement along its heading, d (cm), against the frames' arrival times t (clock
s), is a ramp between two plateaus. A straight line fitted to the ramp's middle (25-75 % of
the travel) crosses the start plateau at ``t_on``; one fitted to its last part (55-93 %: at
steady speed, the spin-up lag died out) crosses the end plateau at ``t_off``. For a stop commanded at ``t_stop`` the car decelerates with its brake lag ``tau_b``
(a first-order lag: the asymptote of its position meets the line at ``t_stop + tau_b``), so::

    latency = t_off - t_stop - radio one-way delay - tau_b

and likewise for the start with the drive's spin-up lag (much longer and less certain: it is
reported, not used). ``brake_lag_s`` is what the user knows of the car (0 if nothing: the
result is then an upper bound by the brake lag). Each run drives forward and then back, so the
car ends where it began.
"""

from __future__ import annotations

import math
import re
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["LatencyResult", "RunTrace", "analyze_run", "measure_latency",
           "write_latency_to_testbed"]


@dataclass
class RunTrace:
    """One start/stop: command times and the frames seen (arrival s, x cm, y cm, theta rad)."""

    t_go: float
    t_stop: float
    frames: list[tuple[float, float, float, float]] = field(default_factory=list)


@dataclass(frozen=True)
class RunResult:
    start_s: float       # seen start - commanded start (includes radio and spin-up lag)
    stop_s: float        # seen stop - commanded stop (includes radio and brake lag)
    travel_cm: float
    speed_cm_s: float


def analyze_run(run: RunTrace) -> RunResult | None:
    """The seen start and stop of one run (None when the car hardly moved or too few frames
    show the motion)."""
    f = np.asarray(run.frames, dtype=np.float64)
    if len(f) < 10:
        return None
    t = f[:, 0]
    before = f[t <= run.t_go]
    if len(before) < 2:
        return None
    x0, y0, th0 = (float(np.median(before[:, k])) for k in (1, 2, 3))
    d = (f[:, 1] - x0) * math.cos(th0) + (f[:, 2] - y0) * math.sin(th0)
    end = d[t >= t[-1] - 0.3]
    if len(end) < 2:
        return None
    d_end = float(np.median(end))
    if abs(d_end) < 2.0:
        return None
    frac = d / d_end

    def line(lo: float, hi: float) -> tuple[float, float] | None:
        sel = (frac > lo) & (frac < hi) & (t > run.t_go)
        if sel.sum() < 3:
            return None
        slope, icpt = np.polyfit(t[sel], d[sel], 1)
        return None if abs(slope) < 1e-6 else (float(slope), float(icpt))

    # the start: the ramp's middle; the stop: its last part, where the drive's spin-up lag
    # has died out (the car is at its steady speed until the stop)
    on, off = line(0.25, 0.75), line(0.55, 0.93)
    if on is None or off is None:
        return None
    t_on = -on[1] / on[0]
    t_off = (d_end - off[1]) / off[0]
    return RunResult(t_on - run.t_go, t_off - run.t_stop, d_end, abs(off[0]))


@dataclass
class LatencyResult:
    latency_ms: float            # the camera latency (the result)
    stop_ms: list[float]         # per run: seen stop - commanded stop
    start_ms: list[float]        # per run: seen start - commanded start
    radio_ms: float              # one-way radio delay subtracted (half the median RTT)
    brake_lag_ms: float          # subtracted
    speeds_cm_s: list[float]
    runs: int
    #: median arrival - capture of the frames that carry a capture time stamp (Zenoh,
    #: V4L2), ms, for comparison; None without stamps
    stamped_ms: float | None = None

    def as_dict(self) -> dict[str, Any]:
        return {"latency_ms": self.latency_ms, "stop_ms": self.stop_ms,
                "start_ms": self.start_ms, "radio_ms": self.radio_ms,
                "brake_lag_ms": self.brake_lag_ms, "speeds_cm_s": self.speeds_cm_s,
                "runs": self.runs, "stamped_ms": self.stamped_ms}


def measure_latency(side: Any, source: Any, tracker: Any, clock: Any, *, speed: float = 10.0,
                    drive_s: float = 1.2, settle_s: float = 1.0, runs: int = 3,
                    brake_lag_s: float = 0.0, period_s: float = 0.05,
                    say: Any = print, timeout_s: float = 60.0) -> LatencyResult:
    """Drive ``runs`` times forward then back (``speed`` cm/s for ``drive_s`` s each) with a
    :class:`~groundstation.mission.ground.LinkSide` ``side``, tracking frames of ``source``
    with ``tracker`` (times on ``clock``); the car is sent stop commands on every exit path.
    Raises RuntimeError (one line) when the link or the tag is not there, or the motion could
    not be measured."""
    frames: list[tuple[float, float, float, float]] = []
    stamped: list[float] = []       # arrival - capture of frames that carry a capture time
    lock = threading.Lock()
    stop = threading.Event()

    def camera() -> None:
        while not stop.is_set():
            fr = source.read(0.1)
            if fr is None:
                if source.ended:
                    return
                continue
            res = tracker.process(fr.image, fr.t)     # in its region of interest: ~1 ms
            if fr.capture_t is not None:
                stamped.append(fr.t - fr.capture_t)
            if res.pose is not None:
                with lock:
                    frames.append((fr.t, res.pose.x, res.pose.y, res.pose.theta))

    th = threading.Thread(target=camera, name="latency-camera", daemon=True)
    th.start()

    def drive(v: float, until: float) -> None:
        nxt = clock.monotonic()
        while clock.monotonic() < until:
            now = clock.monotonic()
            if now >= nxt:
                side.command(0.0, v)
                nxt = now + period_s
            side.poll(min(0.01, max(0.0, nxt - now)))

    traces: list[RunTrace] = []
    try:
        t_end = clock.monotonic() + timeout_s
        while not (side.healthy and frames):
            if clock.monotonic() > t_end:
                raise RuntimeError("no link to the car" if not side.healthy else
                                   "the camera never saw the roof tag")
            drive(0.0, clock.monotonic() + 0.1)
        drive(0.0, clock.monotonic() + settle_s)
        for i in range(runs):
            for sign in (1.0, -1.0):
                t_go = clock.monotonic()
                drive(sign * speed, t_go + drive_s)
                t_stop = clock.monotonic()
                drive(0.0, t_stop + settle_s)
                with lock:
                    seen = [f for f in frames if t_go - settle_s <= f[0]]
                traces.append(RunTrace(t_go, t_stop, seen))
                say(f"run {2 * i + (sign < 0) + 1}/{2 * runs}: {len(seen)} frames")
    finally:
        for _ in range(5):
            side.command(0.0, 0.0)
            side.poll(0.01)
        stop.set()
        th.join(timeout=2.0)
    results = [r for r in (analyze_run(t) for t in traces) if r is not None]
    if len(results) < max(1, len(traces) // 2):
        raise RuntimeError(f"the motion was seen in only {len(results)} of {len(traces)} "
                           "runs (is the car free to drive 15 cm forward and back?)")
    snap = side.link.snapshot() if getattr(side, "link", None) is not None else None
    rtt = getattr(snap, "rtt_ms_median", None)
    radio_ms = 0.0 if rtt is None else 0.5 * float(rtt)
    stops = [1000.0 * r.stop_s for r in results]
    lat = float(np.median(stops)) - radio_ms - 1000.0 * brake_lag_s
    return LatencyResult(latency_ms=max(0.0, lat), stop_ms=stops,
                         start_ms=[1000.0 * r.start_s for r in results], radio_ms=radio_ms,
                         brake_lag_ms=1000.0 * brake_lag_s,
                         speeds_cm_s=[r.speed_cm_s for r in results], runs=len(results),
                         stamped_ms=None if not stamped else 1000.0 * float(np.median(stamped)))


_SECTION = re.compile(r"^\s*\[([^\[\]]+)\]\s*(#.*)?$")


def write_latency_to_testbed(path: str | Path, latency_ms: float) -> None:
    """Set ``[camera] latency_ms`` in ``path`` (testbed.toml), keeping every other line and
    comment; the file is replaced atomically."""
    import os
    import tempfile

    p = Path(path)
    lines = p.read_text(encoding="utf-8").splitlines(keepends=True)
    value = f"latency_ms = {latency_ms:.1f}   # groundstation camera-latency, " \
            f"{time.strftime('%Y-%m-%d')}\n"
    section = None
    start = end = None
    for i, ln in enumerate(lines):
        m = _SECTION.match(ln)
        if m:
            if section == "camera":
                end = i
            section = m.group(1).strip()
            if section == "camera":
                start = i
        elif section == "camera" and re.match(r"^\s*latency_ms\s*=", ln):
            lines[i] = value
            break
    else:
        if start is None:
            lines += ["\n[camera]\n", value]
        else:
            at = end if end is not None else len(lines)
            while at > start + 1 and not lines[at - 1].strip():
                at -= 1
            lines.insert(at, value)
    fd, tmp = tempfile.mkstemp(dir=p.parent, prefix=p.name, suffix=".tmp")
    with os.fdopen(fd, "w", encoding="utf-8") as fh:
        fh.writelines(lines)
    os.replace(tmp, p)
