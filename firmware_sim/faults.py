"""Fault injection: what can go wrong between the car and the ground station, and on the car.

A :class:`FaultProfile` comes from a TOML file (``--faults F.toml``, see
``config/faults-*.toml`` and docs/emulator.md) and/or command-line flags. The radio faults
act on whole frames in each direction (:class:`LinkInjector`): random loss, bursty loss
(Gilbert-Elliott), delay and jitter, byte corruption, and blackout windows. The world applies
the others: emulator restarts, tag occlusion windows and sensor faults.

Every frame the injector drops or corrupts is reported to the truth log with its direction,
sequence number and message type, so that the ground station's counts can be checked exactly.
"""

from __future__ import annotations

import math
import tomllib
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from firmware_sim.config import ConfigError
from firmware_sim.sensor import ADC_MAX, SensorFaults, Window


@dataclass(frozen=True)
class LinkFaultParams:
    """Faults of one direction of the radio link (probabilities per frame)."""

    loss: float = 0.0          # independent random loss
    burst_enter: float = 0.0   # Gilbert-Elliott: P(good -> bad) per frame
    burst_exit: float = 0.3    # P(bad -> good) per frame
    burst_loss: float = 1.0    # loss probability while bad
    delay_ms: float = 0.0      # fixed latency added to every frame
    jitter_ms: float = 0.0     # extra latency, uniform in [0, jitter_ms]
    corrupt: float = 0.0       # probability that one byte of a frame is altered
    reorder: bool = False      # with jitter: let frames overtake each other

    @property
    def active(self) -> bool:
        return (self.loss > 0 or self.burst_enter > 0 or self.delay_ms > 0
                or self.jitter_ms > 0 or self.corrupt > 0)


@dataclass(frozen=True)
class Restart:
    at_s: float
    down_s: float = 0.5


@dataclass(frozen=True)
class FaultProfile:
    up: LinkFaultParams = field(default_factory=LinkFaultParams)     # car -> ground
    down: LinkFaultParams = field(default_factory=LinkFaultParams)   # ground -> car
    blackouts: tuple[Window, ...] = ()
    restarts: tuple[Restart, ...] = ()
    occlusions: tuple[Window, ...] = ()
    sensor: SensorFaults = field(default_factory=SensorFaults)

    def describe(self) -> dict[str, Any]:
        def link(p: LinkFaultParams) -> dict[str, Any]:
            return {k: getattr(p, k) for k in p.__dataclass_fields__}
        return {
            "up": link(self.up), "down": link(self.down),
            "blackouts": [[w.start_s, w.end_s] for w in self.blackouts],
            "restarts": [[r.at_s, r.down_s] for r in self.restarts],
            "occlusions": [[w.start_s, w.end_s] for w in self.occlusions],
            "sensor": {"stuck": [[w.start_s, w.end_s, v] for w, v in self.sensor.stuck],
                       "spike_prob": self.sensor.spike_prob,
                       "spike_adc": self.sensor.spike_adc},
        }


_LINK_KEYS = {"loss", "delay_ms", "jitter_ms", "corrupt", "reorder", "burst"}


def _prob(path: Path, field_name: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not 0.0 <= v <= 1.0:
        raise ConfigError(f"{path}: field '{field_name}' must be a probability in [0, 1], "
                          f"got {v!r}")
    return float(v)


def _nonneg(path: Path, field_name: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or v < 0:
        raise ConfigError(f"{path}: field '{field_name}' must be a number >= 0, got {v!r}")
    return float(v)


def _link(path: Path, name: str, d: Any, base: LinkFaultParams) -> LinkFaultParams:
    if not isinstance(d, dict):
        raise ConfigError(f"{path}: field '{name}' must be a table")
    unknown = sorted(set(d) - _LINK_KEYS)
    if unknown:
        raise ConfigError(f"{path}: unknown field '{name}.{unknown[0]}' "
                          f"(known: {', '.join(sorted(_LINK_KEYS))})")
    kw: dict[str, Any] = {}
    if "loss" in d:
        kw["loss"] = _prob(path, f"{name}.loss", d["loss"])
    if "corrupt" in d:
        kw["corrupt"] = _prob(path, f"{name}.corrupt", d["corrupt"])
    if "delay_ms" in d:
        kw["delay_ms"] = _nonneg(path, f"{name}.delay_ms", d["delay_ms"])
    if "jitter_ms" in d:
        kw["jitter_ms"] = _nonneg(path, f"{name}.jitter_ms", d["jitter_ms"])
    if "reorder" in d:
        if not isinstance(d["reorder"], bool):
            raise ConfigError(f"{path}: field '{name}.reorder' must be true or false")
        kw["reorder"] = d["reorder"]
    if "burst" in d:
        b = d["burst"]
        if not isinstance(b, dict):
            raise ConfigError(f"{path}: field '{name}.burst' must be a table")
        for k, attr in (("enter", "burst_enter"), ("exit", "burst_exit"), ("loss", "burst_loss")):
            if k in b:
                kw[attr] = _prob(path, f"{name}.burst.{k}", b[k])
    return replace(base, **kw)


def _windows(path: Path, name: str, items: Any) -> tuple[Window, ...]:
    if not isinstance(items, list):
        raise ConfigError(f"{path}: field '{name}' must be an array of tables")
    out = []
    for i, w in enumerate(items):
        f = f"{name}[{i}]"
        if not isinstance(w, dict) or "start_s" not in w or "end_s" not in w:
            raise ConfigError(f"{path}: field '{f}' needs start_s and end_s")
        a = _nonneg(path, f + ".start_s", w["start_s"])
        b = _nonneg(path, f + ".end_s", w["end_s"])
        if b <= a:
            raise ConfigError(f"{path}: field '{f}.end_s' must be after start_s")
        out.append(Window(a, b))
    return tuple(out)


def load_faults(path: str | Path) -> FaultProfile:
    """Read a fault profile TOML (format in docs/emulator.md); ConfigError names the field."""
    p = Path(path)
    try:
        with open(p, "rb") as fh:
            d = tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(f"{p}: file not found") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{p}: not UTF-8 text (byte {exc.start})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML ({exc})") from None
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read ({exc.strerror or exc})") from None
    known = {"link", "uplink", "downlink", "blackout", "restart", "occlusion", "sensor", "name",
             "description"}
    unknown = sorted(set(d) - known)
    if unknown:
        raise ConfigError(f"{p}: unknown field '{unknown[0]}' (known: {', '.join(sorted(known))})")
    both = _link(p, "link", d.get("link", {}), LinkFaultParams())
    up = _link(p, "uplink", d.get("uplink", {}), both)
    down = _link(p, "downlink", d.get("downlink", {}), both)
    restarts = []
    for i, r in enumerate(d.get("restart", [])):
        if not isinstance(r, dict) or "at_s" not in r:
            raise ConfigError(f"{p}: field 'restart[{i}]' needs at_s")
        restarts.append(Restart(_nonneg(p, f"restart[{i}].at_s", r["at_s"]),
                                _nonneg(p, f"restart[{i}].down_s", r.get("down_s", 0.5))))
    s = d.get("sensor", {})
    if not isinstance(s, dict):
        raise ConfigError(f"{p}: field 'sensor' must be a table")
    stuck = []
    for i, w in enumerate(s.get("stuck", [])):
        win = _windows(p, "sensor.stuck", [w])[0]
        v = w.get("value")
        if v is not None and (not isinstance(v, int) or not 0 <= v <= ADC_MAX):
            raise ConfigError(f"{p}: field 'sensor.stuck[{i}].value' must be an int 0..1023")
        stuck.append((win, v))
    spike_adc = s.get("spike_adc", ADC_MAX)
    if not isinstance(spike_adc, int) or not 0 <= spike_adc <= ADC_MAX:
        raise ConfigError(f"{p}: field 'sensor.spike_adc' must be an int 0..1023")
    sensor = SensorFaults(tuple(stuck), _prob(p, "sensor.spike_prob", s.get("spike_prob", 0.0)),
                          spike_adc)
    return FaultProfile(up, down, _windows(p, "blackout", d.get("blackout", [])),
                        tuple(restarts), _windows(p, "occlusion", d.get("occlusion", [])), sensor)


# ------------------------------------------------------------------------------ injector
@dataclass(order=True)
class _Pending:
    release_ms: float
    order: int
    data: bytes = field(compare=False)


FrameInfo = Callable[[bytes], tuple[int | None, str]]
"""Given a frame's bytes, its (sequence number, message type name) for the log."""

Log = Callable[[dict[str, Any]], None]


class LinkInjector:
    """One direction of the radio. ``push`` frames in at the sender's time; ``due`` gives
    those that reach the receiver by a time. Dropped and corrupted frames are logged."""

    def __init__(self, params: LinkFaultParams, direction: str, rng: np.random.Generator,
                 log: Log, info: FrameInfo, stream: bool) -> None:
        self.p = params
        self.direction = direction
        self.rng = rng
        self.log = log
        self.info = info
        self.stream = stream
        self.bad = False
        self.queue: deque[_Pending] = deque()
        self._order = 0
        self._last_release = 0.0
        self.dropped = 0
        self.corrupted = 0
        self.passed = 0

    def drop(self, data: bytes, t_ms: int, reason: str) -> None:
        seq, name = self.info(data)
        self.dropped += 1
        self.log({"t_ms": t_ms, "type": "drop", "dir": self.direction, "seq": seq,
                  "msg": name, "reason": reason, "bytes": len(data)})

    def push(self, data: bytes, t_ms: int, blackout: bool = False) -> None:
        p = self.p
        if blackout:
            self.drop(data, t_ms, "blackout")
            return
        if p.burst_enter > 0:
            if self.bad:
                if self.rng.random() < p.burst_exit:
                    self.bad = False
            elif self.rng.random() < p.burst_enter:
                self.bad = True
            if self.bad and self.rng.random() < p.burst_loss:
                self.drop(data, t_ms, "burst")
                return
        if p.loss > 0 and self.rng.random() < p.loss:
            self.drop(data, t_ms, "loss")
            return
        if p.corrupt > 0 and self.rng.random() < p.corrupt:
            data = self._corrupt(data, t_ms)
        release = t_ms + p.delay_ms
        if p.jitter_ms > 0:
            release += float(self.rng.uniform(0.0, p.jitter_ms))
        if not p.reorder:
            release = max(release, self._last_release)
        self._last_release = release
        self._order += 1
        item = _Pending(release, self._order, data)
        if p.reorder and self.queue and release < self.queue[-1].release_ms:
            items = sorted([*self.queue, item])
            self.queue = deque(items)
        else:
            self.queue.append(item)

    def _corrupt(self, data: bytes, t_ms: int) -> bytes:
        seq, name = self.info(data)
        b = bytearray(data)
        lo, hi = (1, len(b) - 1) if self.stream else (0, len(b))
        i = int(self.rng.integers(lo, hi))
        mask = int(self.rng.integers(1, 256))
        if self.stream and b[i] ^ mask == 0:
            mask ^= 0xFF if b[i] != 0xFF else 0x01
        b[i] ^= mask
        self.corrupted += 1
        self.log({"t_ms": t_ms, "type": "corrupt", "dir": self.direction, "seq": seq,
                  "msg": name, "byte": i})
        return bytes(b)

    def next_release_ms(self) -> float:
        return self.queue[0].release_ms if self.queue else math.inf

    def due(self, t_ms: float) -> list[bytes]:
        out = []
        while self.queue and self.queue[0].release_ms <= t_ms:
            out.append(self.queue.popleft().data)
        self.passed += len(out)
        return out


class StreamSplitter:
    """Cuts a COBS byte stream into whole frames (``0x00 body 0x00``) for the injector."""

    def __init__(self) -> None:
        self._buf = b""

    def feed(self, data: bytes) -> list[bytes]:
        buf = self._buf + data
        parts = buf.split(b"\x00")
        self._buf = parts.pop()
        return [b"\x00" + p + b"\x00" for p in parts if p]
