"""The samples CSV written by ``calibrate collect`` and read by ``calibrate fit``.

Format (UTF-8, comma separated, one sample a line)::

    # car=7                       optional comment lines, before the header; "key=value"
    # date=2026-12-13T11:00:00Z   pairs are kept as metadata (car, date, link, ...)
    gray,adc,patch,t_ms           header: gray and adc required, patch and t_ms optional,
    0,131,0,41233.3               no other column, any order
    0,127,0,41266.7

- ``gray``: the patch's printed gray level, a number in 0..255 (0 black, 255 white);
- ``adc``: the raw reading, a number in 0..1023 (10-bit counts, V x 204.8);
- ``patch``: integer index (>= 0) of the patch the car stood on; samples of one patch are
  repeated readings of one spot and give the noise estimate. Without the column each gray
  level counts as one patch;
- ``t_ms``: the sample's time in ms (the car's clock), informative only.

Every value must be finite. Blank lines are ignored.
"""

from __future__ import annotations

import io
import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import numpy.typing as npt

from calibration.atomic import write_text_atomic
from calibration.errors import CalibrationError

COLUMNS = ("gray", "adc", "patch", "t_ms")
REQUIRED = ("gray", "adc")
ADC_MAX = 1023.0
GRAY_MAX = 255.0


@dataclass(frozen=True)
class Samples:
    """Repeated (gray, ADC) readings. Arrays have shape (n,)."""

    gray: npt.NDArray[np.float64]
    adc: npt.NDArray[np.float64]
    patch: npt.NDArray[np.int64]
    t_ms: npt.NDArray[np.float64] | None = None
    meta: dict[str, str] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.gray.shape[0])


def _number(text: str, name: str, path: str, line: int) -> float:
    try:
        value = float(text)
    except ValueError:
        raise CalibrationError(f"{name} {text.strip()!r} is not a number", path=path, line=line) from None
    if not math.isfinite(value):
        raise CalibrationError(f"{name} {text.strip()!r} is not finite", path=path, line=line)
    return value


def parse_samples(text: str, path: str = "<samples>") -> Samples:
    """Parse and validate the CSV text; raises :class:`CalibrationError` naming file and line."""
    meta: dict[str, str] = {}
    header: list[str] | None = None
    grays: list[float] = []
    adcs: list[float] = []
    patches: list[int] = []
    times: list[float] = []
    for lineno, raw in enumerate(io.StringIO(text), start=1):
        line = raw.strip()
        if not line:
            continue
        if line.startswith("#"):
            if header is None:
                body = line[1:].strip()
                if "=" in body:
                    key, _, value = body.partition("=")
                    meta[key.strip()] = value.strip()
            continue
        cells = [c.strip() for c in line.split(",")]
        if header is None:
            for name in cells:
                if name not in COLUMNS:
                    raise CalibrationError(
                        f"unexpected column {name!r} (allowed: {', '.join(COLUMNS)})",
                        path=path, line=lineno,
                    )
            dup = sorted({c for c in cells if cells.count(c) > 1})
            if dup:
                raise CalibrationError(
                    f"column {dup[0]!r} appears twice in the header", path=path, line=lineno
                )
            for name in REQUIRED:
                if name not in cells:
                    raise CalibrationError(f"missing column {name!r} in the header", path=path, line=lineno)
            header = cells
            continue
        if len(cells) != len(header):
            raise CalibrationError(
                f"{len(cells)} fields, the header has {len(header)}", path=path, line=lineno
            )
        row = dict(zip(header, cells, strict=True))
        gray = _number(row["gray"], "gray", path, lineno)
        if not 0.0 <= gray <= GRAY_MAX:
            raise CalibrationError(f"gray {gray:g} outside 0..255", path=path, line=lineno)
        adc = _number(row["adc"], "adc", path, lineno)
        if not 0.0 <= adc <= ADC_MAX:
            raise CalibrationError(f"adc {adc:g} outside 0..1023", path=path, line=lineno)
        grays.append(gray)
        adcs.append(adc)
        if "patch" in row:
            try:
                p = int(row["patch"])
            except ValueError:
                raise CalibrationError(
                    f"patch {row['patch']!r} is not an integer", path=path, line=lineno
                ) from None
            if p < 0:
                raise CalibrationError(f"patch {p} is negative", path=path, line=lineno)
            patches.append(p)
        if "t_ms" in row:
            times.append(_number(row["t_ms"], "t_ms", path, lineno))
    if header is None:
        raise CalibrationError("empty file: no header line 'gray,adc,patch,t_ms'", path=path)
    if not grays:
        raise CalibrationError("no samples after the header", path=path)
    gray_arr = np.asarray(grays, dtype=np.float64)
    if "patch" in header:
        patch_arr = np.asarray(patches, dtype=np.int64)
    else:
        _, inverse = np.unique(gray_arr, return_inverse=True)
        patch_arr = inverse.astype(np.int64)
    return Samples(
        gray=gray_arr,
        adc=np.asarray(adcs, dtype=np.float64),
        patch=patch_arr,
        t_ms=np.asarray(times, dtype=np.float64) if "t_ms" in header else None,
        meta=meta,
    )


def read_samples(path: str | Path) -> Samples:
    """Read and validate a samples CSV file."""
    p = str(path)
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise CalibrationError(f"cannot read: {exc.strerror or exc}", path=p) from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise CalibrationError("not UTF-8 text", path=p) from None
    return parse_samples(text, p)


def format_samples(
    rows: Iterable[tuple[float, float, int, float]], meta: dict[str, str] | None = None
) -> str:
    """CSV text with the full header ``gray,adc,patch,t_ms``; ``meta`` becomes comment lines."""
    out = io.StringIO()
    for key, value in (meta or {}).items():
        out.write(f"# {key}={value}\n")
    out.write(",".join(COLUMNS) + "\n")
    for gray, adc, patch, t_ms in rows:
        out.write(f"{_fmt(gray)},{_fmt(adc)},{int(patch)},{_fmt(t_ms)}\n")
    return out.getvalue()


def _fmt(v: float) -> str:
    """Integers without a decimal point, other values in shortest round-trip form."""
    f = float(v)
    return str(int(f)) if f.is_integer() else repr(f)


def write_samples(
    path: str | Path,
    rows: Iterable[tuple[float, float, int, float]],
    meta: dict[str, str] | None = None,
) -> None:
    """Write the CSV atomically (temporary file, then rename)."""
    write_text_atomic(path, format_samples(rows, meta))
