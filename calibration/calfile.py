"""The ``cal.toml`` file: one car's fitted sensor curve.

```toml
format = 1
date = "2026-12-13T11:20:00Z"     # when the fit was made (UTC, ISO 8601)
car_id = "7"                      # the car the samples came from
[curve]
model = "pchip-isotonic"          # monotone PCHIP through isotonic patch means
gray = [0.0, 8.0, ...]            # knots, strictly increasing, within 0..255
adc = [141.2, 203.9, ...]         # mean reading at each knot, monotone
[range]                           # the working range, in gray levels
min_gray = 0.0
max_gray = 185.4                  # beyond it readings are saturated
slope_threshold = 0.43            # |dADC/dgray| at the range's ends
slope_window = 16.0               # gray levels over which the slope was taken
[noise]
sigma_adc = 12.1                  # pooled within-patch standard deviation
[samples]
total = 3300                      # samples used
patches = 33
rms_residual_adc = 12.0           # RMS of (sample - curve) over all samples
[[patches]]                       # one table per patch: the fit's input summary
patch = 0
gray = 0.0
mean_adc = 141.2
std_adc = 11.9
n = 100
```

:func:`load_calibration` checks every field (presence, type, range, consistency) and raises
:class:`~calibration.errors.CalibrationError` naming the file and the field;
:func:`save_calibration` writes atomically. Floats are written in Python's shortest
round-trip form, so a saved and re-loaded calibration predicts bit for bit the same.
"""

from __future__ import annotations

import itertools
import math
import tomllib
from pathlib import Path
from typing import Any

import tomli_w

from calibration.atomic import write_text_atomic
from calibration.errors import CalibrationError
from calibration.model import Calibration, PatchStat

FORMAT = 1
MODEL = "pchip-isotonic"


def calibration_to_dict(cal: Calibration) -> dict[str, Any]:
    return {
        "format": FORMAT,
        "date": cal.date,
        "car_id": cal.car_id,
        "curve": {"model": MODEL, "gray": list(cal.knots_gray), "adc": list(cal.knots_adc)},
        "range": {
            "min_gray": cal.range_min_gray,
            "max_gray": cal.range_max_gray,
            "slope_threshold": cal.slope_threshold,
            "slope_window": cal.slope_window,
        },
        "noise": {"sigma_adc": cal.sigma_adc},
        "samples": {
            "total": cal.n_samples,
            "patches": len(cal.patches),
            "rms_residual_adc": cal.rms_residual_adc,
        },
        "patches": [
            {"patch": p.patch, "gray": p.gray, "mean_adc": p.mean_adc, "std_adc": p.std_adc, "n": p.n}
            for p in cal.patches
        ],
    }


def dumps_calibration(cal: Calibration) -> str:
    return tomli_w.dumps(calibration_to_dict(cal))


def save_calibration(path: str | Path, cal: Calibration) -> None:
    """Write ``cal`` to ``path`` atomically."""
    write_text_atomic(path, dumps_calibration(cal))


class _Reader:
    def __init__(self, path: str) -> None:
        self.path = path

    def err(self, name: str, message: str) -> CalibrationError:
        return CalibrationError(message, path=self.path, field=name)

    def get(self, table: dict[str, Any], key: str, prefix: str) -> Any:
        name = f"{prefix}{key}"
        if key not in table:
            raise self.err(name, "missing")
        return table[key]

    def table(self, table: dict[str, Any], key: str, prefix: str = "") -> dict[str, Any]:
        v = self.get(table, key, prefix)
        if not isinstance(v, dict):
            raise self.err(f"{prefix}{key}", f"expected a table, got {_kind(v)}")
        return v

    def string(self, table: dict[str, Any], key: str, prefix: str = "") -> str:
        v = self.get(table, key, prefix)
        if not isinstance(v, str):
            raise self.err(f"{prefix}{key}", f"expected a string, got {_kind(v)}")
        return v

    def integer(self, table: dict[str, Any], key: str, prefix: str = "", minimum: int = 0) -> int:
        v = self.get(table, key, prefix)
        if isinstance(v, bool) or not isinstance(v, int):
            raise self.err(f"{prefix}{key}", f"expected an integer, got {_kind(v)}")
        if v < minimum:
            raise self.err(f"{prefix}{key}", f"must be >= {minimum}, got {v}")
        return v

    def number(
        self, table: dict[str, Any], key: str, prefix: str = "", *, allow_nan: bool = False
    ) -> float:
        name = f"{prefix}{key}"
        v = self.get(table, key, prefix)
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise self.err(name, f"expected a number, got {_kind(v)}")
        f = float(v)
        if math.isinf(f) or (math.isnan(f) and not allow_nan):
            raise self.err(name, f"must be finite, got {f}")
        return f

    def numbers(self, table: dict[str, Any], key: str, prefix: str = "") -> list[float]:
        name = f"{prefix}{key}"
        v = self.get(table, key, prefix)
        if not isinstance(v, list):
            raise self.err(name, f"expected an array of numbers, got {_kind(v)}")
        out: list[float] = []
        for i, x in enumerate(v):
            if isinstance(x, bool) or not isinstance(x, int | float):
                raise self.err(f"{name}[{i}]", f"expected a number, got {_kind(x)}")
            if not math.isfinite(float(x)):
                raise self.err(f"{name}[{i}]", f"must be finite, got {x}")
            out.append(float(x))
        return out


def _kind(v: Any) -> str:
    if isinstance(v, bool):
        return "a boolean"
    if isinstance(v, int):
        return "an integer"
    if isinstance(v, float):
        return "a float"
    if isinstance(v, str):
        return "a string"
    if isinstance(v, list):
        return "an array"
    if isinstance(v, dict):
        return "a table"
    return type(v).__name__


def calibration_from_dict(doc: dict[str, Any], path: str = "<cal.toml>") -> Calibration:
    """Validate a parsed ``cal.toml`` and build the :class:`Calibration`."""
    r = _Reader(path)
    fmt = r.integer(doc, "format")
    if fmt != FORMAT:
        raise r.err("format", f"unsupported format {fmt} (this program reads {FORMAT})")
    date = r.string(doc, "date")
    car_id = r.string(doc, "car_id")
    curve = r.table(doc, "curve")
    model = r.string(curve, "model", "curve.")
    if model != MODEL:
        raise r.err("curve.model", f"unknown model {model!r} (expected {MODEL!r})")
    kg = r.numbers(curve, "gray", "curve.")
    ka = r.numbers(curve, "adc", "curve.")
    if len(kg) < 2:
        raise r.err("curve.gray", "needs two knots or more")
    if len(ka) != len(kg):
        raise r.err("curve.adc", f"has {len(ka)} values, curve.gray has {len(kg)}")
    if any(b <= a for a, b in itertools.pairwise(kg)):
        raise r.err("curve.gray", "must be strictly increasing")
    if kg[0] < 0 or kg[-1] > 255:
        raise r.err("curve.gray", "must lie within 0..255")
    if any(x < 0 or x > 1023 for x in ka):
        raise r.err("curve.adc", "must lie within 0..1023")
    d = [b - a for a, b in itertools.pairwise(ka)]
    if not (all(x >= 0 for x in d) or all(x <= 0 for x in d)):
        raise r.err("curve.adc", "must be monotone")
    rng = r.table(doc, "range")
    rmin = r.number(rng, "min_gray", "range.")
    rmax = r.number(rng, "max_gray", "range.")
    thr = r.number(rng, "slope_threshold", "range.")
    win = r.number(rng, "slope_window", "range.")
    if not kg[0] <= rmin < rmax <= kg[-1]:
        raise r.err("range.max_gray", f"range {rmin:g}..{rmax:g} must lie within the knots {kg[0]:g}..{kg[-1]:g}")
    if thr <= 0:
        raise r.err("range.slope_threshold", "must be positive")
    if win <= 0:
        raise r.err("range.slope_window", "must be positive")
    noise = r.table(doc, "noise")
    sigma = r.number(noise, "sigma_adc", "noise.")
    if sigma <= 0:
        raise r.err("noise.sigma_adc", "must be positive")
    smp = r.table(doc, "samples")
    total = r.integer(smp, "total", "samples.")
    npatch = r.integer(smp, "patches", "samples.")
    rms = r.number(smp, "rms_residual_adc", "samples.", allow_nan=True)
    raw_patches = r.get(doc, "patches", "")
    if not isinstance(raw_patches, list):
        raise r.err("patches", f"expected an array of tables, got {_kind(raw_patches)}")
    patches: list[PatchStat] = []
    for i, p in enumerate(raw_patches):
        pre = f"patches[{i}]."
        if not isinstance(p, dict):
            raise r.err(f"patches[{i}]", f"expected a table, got {_kind(p)}")
        patches.append(
            PatchStat(
                patch=r.integer(p, "patch", pre),
                gray=r.number(p, "gray", pre),
                mean_adc=r.number(p, "mean_adc", pre),
                std_adc=r.number(p, "std_adc", pre),
                n=r.integer(p, "n", pre, minimum=1),
            )
        )
    if len(patches) != npatch:
        raise r.err("samples.patches", f"says {npatch}, the file lists {len(patches)} patches")
    if patches and sum(p.n for p in patches) != total:
        raise r.err("samples.total", f"says {total}, the patches add up to {sum(p.n for p in patches)}")
    try:
        return Calibration(
            knots_gray=tuple(kg),
            knots_adc=tuple(ka),
            range_min_gray=rmin,
            range_max_gray=rmax,
            sigma_adc=sigma,
            slope_threshold=thr,
            slope_window=win,
            car_id=car_id,
            date=date,
            n_samples=total,
            rms_residual_adc=rms,
            patches=tuple(patches),
        )
    except ValueError as exc:  # every condition is checked above; this is a safety net
        raise CalibrationError(str(exc), path=path) from None


def load_calibration(path: str | Path) -> Calibration:
    """Read and validate ``cal.toml``."""
    p = str(path)
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise CalibrationError(f"cannot read: {exc.strerror or exc}", path=p) from None
    try:
        doc = tomllib.loads(data.decode("utf-8"))
    except UnicodeDecodeError:
        raise CalibrationError("not UTF-8 text", path=p) from None
    except tomllib.TOMLDecodeError as exc:
        raise CalibrationError(f"invalid TOML: {exc}", path=p) from None
    return calibration_from_dict(doc, p)
