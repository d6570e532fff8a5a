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
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Protocol

from calibration.errors import CalibrationError
from calibration.samples import write_samples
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
        self.decoder: StreamDecoder | DatagramDecoder = (
            DatagramDecoder(key) if transport.datagram else StreamDecoder(key)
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
    if samples < 2:
        raise CalibrationError("--samples must be at least 2 (the noise needs repeats)")
    if discard < 0:
        raise CalibrationError("--discard must be >= 0")
    if not settle_ms >= 0:
        raise CalibrationError("--settle-ms must be >= 0")
    if not targets:
        raise CalibrationError("no patches to visit")
    try:
        transport = open_transport(link, role="ground")
    except Exception as exc:
        raise CalibrationError(f"cannot open link {link!r}: {exc}") from None
    reader = _Reader(transport, key)
    reader.start()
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
            while True:  # everything read before Enter belongs to the previous spot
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
                        f"no ADC readings from {link} for {timeout_s:g} s (patch #{tgt.index})"
                    ) from None
                if t_ms + reader.offset_ms < start_ms:  # taken before Enter + settle
                    continue
                if skipped < discard:
                    skipped += 1
                    continue
                got.append((t_ms, adc))
                if len(got) % step == 0 or len(got) == samples:
                    say(f"PROGRESS patch={tgt.index} n={len(got)}/{samples}")
            vals = [a for _, a in got]
            mean = sum(vals) / len(vals)
            std = (sum((v - mean) ** 2 for v in vals) / (len(vals) - 1)) ** 0.5
            say(f"DONE patch={tgt.index} gray={tgt.gray} n={len(vals)} mean={mean:.1f} std={std:.1f}")
            rows.extend((float(tgt.gray), float(a), tgt.index, t) for t, a in got)
            if reader.error:
                raise CalibrationError(reader.error)
    finally:
        reader.stop.set()
        reader.join(timeout=2.0)
        transport.close()
    info = dict(meta or {})
    if reader.car_id is not None:
        info.setdefault("car", str(reader.car_id))
    info.setdefault("date", datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ"))
    info.setdefault("link", link)
    write_samples(out, rows, info)
    say(f"WROTE {out} rows={len(rows)} patches={len(targets)}")
    return len(rows)
