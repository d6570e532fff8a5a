"""A cal.toml for the emulated car, made the way a user makes one for a real car.

1. ``calibrate strip`` prints the calibration strip (gray patches) and its ``strip.toml``;
2. the emulator is started with the strip as its floor (``firmware-sim --lockstep --floor
   strip.toml``) and the car is put on each patch in turn (the lockstep PLACE request stands in
   for the user's hand and ``calibrate collect``'s Enter key); the ADC readings the car radios
   are decoded from its frames and written as ``calibrate collect``'s samples CSV;
3. ``calibrate fit`` fits the curve and writes ``cal.toml``.

The ground station never reads the emulator's hidden curve: it only sees the car's frames.
The result is cached in a folder keyed by the testbed file and the emulator's noise setting,
so only the first ``sim`` or ``demo`` pays the ~10 s.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Callable
from pathlib import Path

from groundstation.sim.lockstep import LockstepClient
from protocol.codec import StreamDecoder
from protocol.messages import AdcBatch

__all__ = ["emulator_calibration"]

#: Readings kept per patch (after settling).
SAMPLES_PER_PATCH = 600
#: Gray levels of the strip: every 8 levels and the two ends.
LEVELS = "0:255:8"
EMPTY_ARENA = 'name = "calibration-strip"\nsize = [140.0, 140.0]\n'


#: the emulated car's id (``firmware-sim --car-id``'s default), written into its cal.toml so
#: that ``groundstation check`` finds the calibration to be this car's
CAR_ID = 1


def _key(testbed: Path, extra_args: list[str]) -> str:
    h = hashlib.sha256()
    h.update(testbed.read_bytes())
    h.update("\0".join([LEVELS, str(SAMPLES_PER_PATCH), f"car={CAR_ID}", *extra_args]).encode())
    return h.hexdigest()[:16]


def emulator_calibration(cache_dir: str | Path, testbed: str | Path, *,
                         emulator_args: list[str] | None = None,
                         say: Callable[[str], None] = print) -> Path:
    """Path of a cal.toml for the emulated car (made now, or taken from ``cache_dir``)."""
    from calibration.cli import main as calibrate_main
    from calibration.samples import write_samples
    from calibration.strip import load_strip

    extra = list(emulator_args or [])
    tb = Path(testbed)
    folder = Path(cache_dir) / f"emucal-{_key(tb, extra)}"
    cal = folder / "cal.toml"
    if cal.exists():
        return cal
    folder.mkdir(parents=True, exist_ok=True)
    say(f"calibrating the emulated car's sensor (calibrate strip/fit, cached in {folder})")
    strip_png = folder / "strip.png"
    strip_toml = folder / "strip.toml"
    rc = calibrate_main(["strip", "--out", str(strip_png), "--toml", str(strip_toml),
                         "--levels", LEVELS])
    if rc != 0:
        raise RuntimeError(f"calibrate strip failed with status {rc}")
    strip = load_strip(strip_toml)
    arena = folder / "strip-arena.toml"
    arena.write_text(EMPTY_ARENA)
    first = strip.patches[0].center
    rows: list[tuple[float, float, int, float]] = []
    args = ["--arena", str(arena), "--floor", str(strip_toml), "--testbed", str(tb),
            "--start", f"{first[0]},{first[1]},0", "--no-camera", *extra]
    with LockstepClient(args) as sim:
        for patch in strip.patches:
            cx, cy = patch.center
            sim.place(cx, cy, 0.0)
            dec = StreamDecoder()
            sim.step(500)          # settle, readings discarded
            t_ms = 0
            kept: list[tuple[float, float, int, float]] = []
            while len(kept) < SAMPLES_PER_PATCH:
                st = sim.step(200)
                t_ms = st.t_ms
                for f in dec.feed(st.radio, t_ms):
                    m = f.msg
                    if isinstance(m, AdcBatch):
                        for i, a in enumerate(m.samples):
                            kept.append((float(patch.gray), float(a), patch.index,
                                         m.t0_ms + i * m.period_us / 1000.0))
                if t_ms > 3_600_000:
                    raise RuntimeError("the emulated car sends no ADC readings")
            rows.extend(kept[:SAMPLES_PER_PATCH])
    if not rows or not all(math.isfinite(r[1]) for r in rows):
        raise RuntimeError("no usable readings from the emulated car")
    samples = folder / "samples.csv"
    write_samples(samples, rows, {"car": str(CAR_ID), "link": "lockstep"})
    tmp = folder / "cal.tmp.toml"
    rc = calibrate_main(["fit", str(samples), "--out", str(tmp), "--car", str(CAR_ID)])
    if rc != 0:
        raise RuntimeError(f"calibrate fit failed with status {rc}")
    tmp.replace(cal)
    return cal
