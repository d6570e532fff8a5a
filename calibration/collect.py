"""``calibrate collect``: record ADC samples patch by patch from a live link.

Guided mode. For each patch, in the strip's order:

1. print on stderr one prompt line, machine-readable up to the two spaces before ``(``::

       PLACE patch=3 gray=24 x=57.00 y=108.50  (put the car on patch #3, then press Enter)

   (``x`` and ``y``, the patch centre in cm on the floor, only when a ``strip.toml`` is given);
2. wait for a line on stdin (Enter);
3. drop every reading taken before Enter + ``settle_ms`` (the hand leaving, the car settling),
   then the next ``discard`` readings, then record ``samples`` readings from the live
   ``AdcBatch`` packets, printing ``PROGRESS patch=3 n=40/100`` lines on stderr as they come;
4. print ``DONE patch=3 gray=24 n=100 mean=412.3 std=11.8``.

At the end the CSV (``gray,adc,patch,t_ms``; see :mod:`calibration.samples`) is written
atomically; nothing is written if the run stops early (stdin closed, link lost, no readings
for ``timeout_s``, Ctrl-C).

When was a reading taken? Each ``AdcBatch`` carries the car's clock (``t0_ms``, ``period_us``).
The offset between the car's clock and ours is estimated as the smallest ``arrival - t_car``
seen so far (the link's latency only ever adds to it, so the minimum converges to the offset
plus the smallest latency); a reading is taken at ``t_car + offset`` on our clock. A reading
counts for a patch only if it was taken at least ``settle_ms`` after Enter, so batches still in
flight from the previous spot can never leak into the next patch. The estimate restarts when
the car reboots (a new ``Hello`` boot id, or its clock going backwards).
"""

from __future__ import annotations

import math
import queue
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Protocol

from calibration.camera import Fix, FrameGrabber, Geometry, Tracker, patch_at
from calibration.errors import CalibrationError
from calibration.samples import write_samples
from calibration.strip import Strip
from protocol.codec import DatagramDecoder, StreamDecoder
from protocol.errors import LinkLost
from protocol.messages import AdcBatch, Hello
from protocol.transports import Transport, open_transport


class LineSource(Protocol):
    """What collect reads the user's Enter from (``sys.stdin``)."""

    def readline(self) -> str: ...


class TextSink(Protocol):
    """Where collect writes its prompts and progress (``sys.stderr``)."""

    def write(self, s: str, /) -> int: ...

    def flush(self) -> None: ...


def now_ms() -> float:
    """Our clock, in ms (monotonic)."""
    return time.monotonic() * 1000.0


@dataclass(frozen=True)
class Target:
    """One patch to visit."""

    index: int
    gray: int
    center: tuple[float, float] | None = None


class _Reader(threading.Thread):
    """Reads the transport, decodes frames, queues ``(t_ms, adc)`` readings."""

    def __init__(self, transport: Transport, key: bytes | None) -> None:
        super().__init__(name="calibrate-collect-reader", daemon=True)
        self.transport = transport
        # follow_hello: signatures are bound to the car's boot, learnt from its Hello
        self.decoder: StreamDecoder | DatagramDecoder = (
            DatagramDecoder(key, follow_hello=True)
            if transport.datagram
            else StreamDecoder(key, follow_hello=True)
        )
        self.readings: queue.Queue[tuple[float, int]] = queue.Queue()
        self.car_id: int | None = None
        self.boot_id: int | None = None
        self.error: str | None = None
        self.stop = threading.Event()
        self.offset_ms = math.inf  # our clock (now_ms()) minus the car's clock, upper bound
        self._last_car_ms = -math.inf

    def run(self) -> None:
        try:
            while not self.stop.is_set():
                data = self.transport.read(0.1)
                if not data:
                    continue
                now = now_ms()
                for frame in self.decoder.feed(data, int(now)):
                    msg = frame.msg
                    if isinstance(msg, AdcBatch):
                        step = msg.period_us / 1000.0
                        last = msg.t0_ms + (len(msg.samples) - 1) * step
                        if last < self._last_car_ms - 1000.0:  # the car's clock restarted
                            self.offset_ms = math.inf
                        self._last_car_ms = last
                        self.offset_ms = min(self.offset_ms, now - last)
                        for i, v in enumerate(msg.samples):
                            self.readings.put((msg.t0_ms + i * step, int(v)))
                    elif isinstance(msg, Hello):
                        if self.boot_id is not None and msg.boot_id != self.boot_id:
                            self.offset_ms = math.inf
                        self.boot_id = msg.boot_id
                        self.car_id = msg.car_id
        except LinkLost as exc:
            self.error = f"link lost: {exc}"
        except Exception as exc:  # reported to the main thread, which exits with status 2
            self.error = f"link error: {type(exc).__name__}: {exc}"


def _record(
    reader: _Reader,
    link: str,
    index: int,
    start_ms: float,
    samples: int,
    discard: int,
    timeout_s: float,
    say: Callable[[str], None],
) -> list[tuple[float, int]]:
    """``samples`` readings taken at or after ``start_ms`` (our clock), after ``discard``."""
    while True:  # everything queued now arrived before start_ms - settle: not this spot
        try:
            reader.readings.get_nowait()
        except queue.Empty:
            break
    got: list[tuple[float, int]] = []
    skipped = 0
    step = max(1, samples // 5)
    while len(got) < samples:
        try:
            t_ms, adc = reader.readings.get(timeout=timeout_s)
        except queue.Empty:
            if reader.error:
                raise CalibrationError(reader.error) from None
            raise CalibrationError(
                f"no ADC readings from {link} for {timeout_s:g} s (patch #{index})"
            ) from None
        if t_ms + reader.offset_ms < start_ms:  # taken before the car was in place
            continue
        if skipped < discard:
            skipped += 1
            continue
        got.append((t_ms, adc))
        if len(got) % step == 0 or len(got) == samples:
            say(f"PROGRESS patch={index} n={len(got)}/{samples}")
    if reader.error:
        raise CalibrationError(reader.error)
    return got


def _summary(got: list[tuple[float, int]]) -> tuple[float, float]:
    vals = [a for _, a in got]
    mean = sum(vals) / len(vals)
    return mean, (sum((v - mean) ** 2 for v in vals) / (len(vals) - 1)) ** 0.5


def collect(
    link: str,
    targets: Sequence[Target],
    *,
    samples: int = 100,
    discard: int = 3,
    settle_ms: float = 300.0,
    timeout_s: float = 10.0,
    key: bytes | None = None,
    stdin: LineSource,
    stderr: TextSink,
    out: str | Path,
    meta: dict[str, str] | None = None,
) -> int:
    """Run the guided collection and write ``out``; returns the number of rows written.

    Raises :class:`CalibrationError` on any failure (nothing is written then).
    """
    _check(samples, discard, settle_ms)
    if not targets:
        raise CalibrationError("no patches to visit")
    transport, reader = _open(link, key)
    rows: list[tuple[float, float, int, float]] = []

    def say(text: str) -> None:
        stderr.write(text + "\n")
        stderr.flush()

    try:
        for k, tgt in enumerate(targets):
            where = "" if tgt.center is None else f" x={tgt.center[0]:.2f} y={tgt.center[1]:.2f}"
            say(
                f"PLACE patch={tgt.index} gray={tgt.gray}{where}  "
                f"(put the car on patch #{tgt.index}, gray {tgt.gray}, then press Enter; "
                f"{k + 1}/{len(targets)})"
            )
            if not stdin.readline():
                raise CalibrationError(f"stdin closed before patch #{tgt.index} was placed")
            start_ms = now_ms() + settle_ms
            got = _record(reader, link, tgt.index, start_ms, samples, discard, timeout_s, say)
            mean, std = _summary(got)
            say(f"DONE patch={tgt.index} gray={tgt.gray} n={len(got)} mean={mean:.1f} std={std:.1f}")
            rows.extend((float(tgt.gray), float(a), tgt.index, t) for t, a in got)
    finally:
        reader.stop.set()
        reader.join(timeout=2.0)
        transport.close()
    _write(out, rows, reader, link, meta, say, len(targets))
    return len(rows)


def _write(
    out: str | Path,
    rows: list[tuple[float, float, int, float]],
    reader: _Reader,
    link: str,
    meta: dict[str, str] | None,
    say: Callable[[str], None],
    n_patches: int,
) -> None:
    info = dict(meta or {})
    if reader.car_id is not None:
        info.setdefault("car", str(reader.car_id))
    info.setdefault("date", datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ"))
    info.setdefault("link", link)
    write_samples(out, rows, info)
    say(f"WROTE {out} rows={len(rows)} patches={n_patches}")


def _check(samples: int, discard: int, settle_ms: float) -> None:
    if samples < 2:
        raise CalibrationError("--samples must be at least 2 (the noise needs repeats)")
    if discard < 0:
        raise CalibrationError("--discard must be >= 0")
    if not settle_ms >= 0:
        raise CalibrationError("--settle-ms must be >= 0")


def _open(link: str, key: bytes | None) -> tuple[Transport, _Reader]:
    try:
        transport = open_transport(link, role="ground")
    except Exception as exc:
        raise CalibrationError(f"cannot open link {link!r}: {exc}") from None
    reader = _Reader(transport, key)
    reader.start()
    return transport, reader


def collect_with_camera(
    link: str,
    strip: Strip,
    camera: str,
    geometry: Geometry,
    *,
    samples: int = 100,
    discard: int = 3,
    settle_ms: float = 300.0,
    timeout_s: float = 10.0,
    still_cm: float = 0.5,
    key: bytes | None = None,
    stderr: TextSink,
    out: str | Path,
    meta: dict[str, str] | None = None,
) -> int:
    """Camera mode: the user puts the car on the patches in any order; the overhead camera
    says which patch it is on. Prompts (stderr)::

        FIND remaining=33  (put the car on a patch not measured yet: #0 #1 ...)
        ON patch=5 gray=40 x=63.02 y=95.97
        PROGRESS patch=5 n=20/100 ...
        DONE patch=5 gray=40 n=100 mean=332.6 std=12.1      (or MOVED patch=5 ...: again)

    A patch counts once the sensor (roof tag centre plus ``car.sensor_offset``, parallax
    corrected) lies 1.5 cm or more inside it in two consecutive frames less than ``still_cm``
    apart; readings taken ``settle_ms`` after the first of them are recorded; a frame after the
    last reading must still show the car on the patch, else the patch is measured again.
    Returns the number of rows written; raises :class:`CalibrationError` (nothing written).
    """
    _check(samples, discard, settle_ms)
    tracker = Tracker(geometry)
    grabber = FrameGrabber(camera)
    grabber.start()
    try:
        transport, reader = _open(link, key)
    except BaseException:
        grabber.close()
        raise
    rows: list[tuple[float, float, int, float]] = []
    remaining = {p.index: p for p in strip.patches}
    last = 0

    def say(text: str) -> None:
        stderr.write(text + "\n")
        stderr.flush()

    def frame_fix() -> Fix | None:
        nonlocal last
        fr = grabber.next_frame(last, timeout_s)
        if fr is None:
            raise CalibrationError(grabber.error or f"no frame from camera {camera!r} for "
                                   f"{timeout_s:g} s")
        last, t_ms, img = fr
        return tracker.locate(img, t_ms)

    try:
        while remaining:
            left = " ".join(f"#{i}" for i in sorted(remaining))
            say(f"FIND remaining={len(remaining)}  (put the car on a patch not measured yet: {left})")
            prev: tuple[int, Fix] | None = None
            while True:
                fix = frame_fix()
                patch = None if fix is None else patch_at(strip, fix.x, fix.y)
                if fix is None or patch is None or patch.index not in remaining:
                    prev = None
                    continue
                if prev is not None and prev[0] == patch.index and \
                        math.hypot(fix.x - prev[1].x, fix.y - prev[1].y) < still_cm:
                    break
                prev = (patch.index, fix)
            first = prev[1]
            say(f"ON patch={patch.index} gray={patch.gray} x={fix.x:.2f} y={fix.y:.2f}")
            got = _record(reader, link, patch.index, first.t_ms + settle_ms, samples, discard,
                          timeout_s, say)
            after = frame_fix()
            if after is None or patch_at(strip, after.x, after.y) != patch or \
                    math.hypot(after.x - fix.x, after.y - fix.y) > 2 * still_cm:
                say(f"MOVED patch={patch.index}  (the car left the patch while measuring; "
                    "measure it again)")
                continue
            mean, std = _summary(got)
            say(f"DONE patch={patch.index} gray={patch.gray} n={len(got)} mean={mean:.1f} "
                f"std={std:.1f}")
            rows.extend((float(patch.gray), float(a), patch.index, t) for t, a in got)
            del remaining[patch.index]
    finally:
        reader.stop.set()
        reader.join(timeout=2.0)
        transport.close()
        grabber.close()
    _write(out, rows, reader, link, meta, say, len(strip.patches))
    return len(rows)
