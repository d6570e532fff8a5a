"""The C firmware core (``firmware/``) behind the interface of :class:`firmware_sim.firmware.
Firmware`, through ctypes and an emulated HAL.

The emulator drives the same core that is flashed onto the car: ``fw_receive`` with radio
bytes, ``fw_tick`` on the timer, ``fw_next_deadline`` to know when; the core reaches the
simulated car through a ``fw_hal`` whose functions are Python callbacks (ADC read from the
floor sensor, the drive setpoint to the vehicle, frames to the radio, the key and the boot
counter from an in-memory "EEPROM"). The library is built on first use
(:mod:`firmware_sim.cbuild`).
"""

from __future__ import annotations

import ctypes
from collections.abc import Callable
from pathlib import Path
from typing import Any

from firmware_sim.cbuild import build
from firmware_sim.firmware import Executed, FirmwareSettings, Hal, OutFrame, Refused
from protocol.codec import DatagramDecoder, StreamDecoder
from protocol.link import LinkStats
from protocol.messages import Mode

STORE_KEY = 1
STORE_BOOT_COUNTER = 2
TRACE_EXECUTED = 1
TRACE_MODE = 2
TRACE_REFUSED = 3
_WHY = {1: "command {id}", 2: "watchdog", 4: "estop engage (session {id:#010x})",
        5: "estop release (session {id:#010x})"}

_U32 = ctypes.c_uint32
_P = ctypes.c_void_p
_MILLIS = ctypes.CFUNCTYPE(_U32, _P)
_ADC = ctypes.CFUNCTYPE(ctypes.c_int32, _P, _U32)
_DRIVE = ctypes.CFUNCTYPE(None, _P, ctypes.c_double, ctypes.c_double)
_WRITE = ctypes.CFUNCTYPE(None, _P, ctypes.POINTER(ctypes.c_uint8), ctypes.c_size_t)
_READ = ctypes.CFUNCTYPE(ctypes.c_size_t, _P, ctypes.POINTER(ctypes.c_uint8), ctypes.c_size_t)
_COUNT = ctypes.CFUNCTYPE(_U32, _P)
_BOOL = ctypes.CFUNCTYPE(ctypes.c_bool, _P)
_I32 = ctypes.CFUNCTYPE(ctypes.c_int32, _P)
_SREAD = ctypes.CFUNCTYPE(ctypes.c_bool, _P, ctypes.c_uint8, ctypes.POINTER(ctypes.c_uint8),
                          ctypes.c_size_t)
_SWRITE = ctypes.CFUNCTYPE(None, _P, ctypes.c_uint8, ctypes.POINTER(ctypes.c_uint8),
                           ctypes.c_size_t)
_TRACE = ctypes.CFUNCTYPE(None, _P, ctypes.c_uint8, _U32, _U32, _U32, _U32, _U32)


class FwConfig(ctypes.Structure):
    """``fw_config`` of firmware/fw.h (same field order and types)."""

    _fields_ = [("car_id", ctypes.c_uint16), ("batch_size", ctypes.c_uint8),
                ("status_period_ms", ctypes.c_uint16), ("watchdog_ms", ctypes.c_uint16),
                ("hello_period_ms", ctypes.c_uint16), ("lease_ms", ctypes.c_uint16),
                ("adc_rate_mhz", _U32),
                ("period_us", _U32), ("max_speed", ctypes.c_double),
                ("max_curvature", ctypes.c_double), ("datagram", ctypes.c_bool)]


class FwHal(ctypes.Structure):
    """``fw_hal`` of firmware/hal.h."""

    _fields_ = [("ctx", _P), ("millis", _MILLIS), ("adc_read", _ADC), ("set_drive", _DRIVE),
                ("uart_write", _WRITE), ("uart_read", _READ), ("collision_count", _COUNT),
                ("in_contact", _BOOL), ("battery_mv", _I32), ("storage_read", _SREAD),
                ("storage_write", _SWRITE), ("trace", _TRACE)]


_LIBS: dict[bool, ctypes.CDLL] = {}


def load_library(sanitize: bool = False, path: str | Path | None = None) -> ctypes.CDLL:
    """The core as a ctypes library (built on first use; cached per process)."""
    if path is None and sanitize in _LIBS:
        return _LIBS[sanitize]
    lib = ctypes.CDLL(str(path or build(sanitize)))
    vp = ctypes.c_void_p
    lib.fw_host_sizeof.restype = ctypes.c_size_t
    lib.fw_host_config_sizeof.restype = ctypes.c_size_t
    lib.fw_host_hal_sizeof.restype = ctypes.c_size_t
    lib.fw_init.argtypes = [vp, ctypes.POINTER(FwConfig), ctypes.POINTER(FwHal), _U32, _U32]
    lib.fw_init.restype = ctypes.c_bool
    lib.fw_receive.argtypes = [vp, ctypes.c_char_p, ctypes.c_size_t, _U32]
    lib.fw_receive.restype = None
    lib.fw_tick.argtypes = [vp, _U32]
    lib.fw_tick.restype = None
    lib.fw_next_deadline.argtypes = [vp]
    lib.fw_next_deadline.restype = _U32
    for name, res in (("fw_host_mode", ctypes.c_uint8), ("fw_host_last_command_id", _U32),
                      ("fw_host_collisions_seen", _U32), ("fw_host_owner", _U32),
                      ("fw_host_refused", ctypes.c_uint16), ("fw_host_estop", ctypes.c_bool),
                      ("fw_host_signing", ctypes.c_bool)):
        f = getattr(lib, name)
        f.argtypes = [vp]
        f.restype = res
    lib.fw_host_drive.argtypes = [vp, ctypes.POINTER(ctypes.c_double),
                                  ctypes.POINTER(ctypes.c_double)]
    lib.fw_host_drive.restype = None
    lib.fw_host_stats.argtypes = [vp, ctypes.POINTER(_U32)]
    lib.fw_host_stats.restype = None
    if lib.fw_host_config_sizeof() != ctypes.sizeof(FwConfig) or \
            lib.fw_host_hal_sizeof() != ctypes.sizeof(FwHal):
        raise RuntimeError("firmware/fw.h and firmware_sim/cfirmware.py disagree on a layout")
    if path is None:
        _LIBS[sanitize] = lib
    return lib


def config_for(settings: FirmwareSettings, datagram: bool) -> FwConfig:
    """The C configuration equivalent to ``settings`` (same rounding as firmware.py)."""
    rate_mhz = round(settings.adc_rate_hz * 1000)
    return FwConfig(car_id=settings.car_id, batch_size=settings.batch_size,
                    status_period_ms=settings.status_period_ms,
                    watchdog_ms=settings.watchdog_ms, hello_period_ms=settings.hello_period_ms,
                    lease_ms=settings.lease_ms,
                    adc_rate_mhz=rate_mhz, period_us=round(1_000_000 / settings.adc_rate_hz),
                    max_speed=float(settings.max_speed),
                    max_curvature=1.0 / settings.min_turning_radius, datagram=datagram)


class CFirmware:
    """The C core with the interface of :class:`firmware_sim.firmware.Firmware`.

    settings, hal, boot_id, key, datagram, timestamp_base_ms, boot_ms: as for ``Firmware``;
    the key and ``timestamp_base_ms >> 32`` (the boot counter) go into the emulated persistent
    storage, where the core reads them at init as it would from EEPROM.
    """

    def __init__(self, settings: FirmwareSettings, hal: Hal, boot_id: int,
                 key: bytes | None = None, datagram: bool = False, timestamp_base_ms: int = 0,
                 boot_ms: int = 0, *, sanitize: bool = False) -> None:
        if timestamp_base_ms % (1 << 32):
            raise ValueError("the C firmware's timestamp base is boot_counter << 32")
        if key is not None and len(key) != 32:
            raise ValueError(f"signing key must be 32 bytes, got {len(key)}")
        self.settings = settings
        self.hal = hal
        self.boot_id = boot_id
        self.key = key
        self.datagram = datagram
        self.timestamp_base_ms = timestamp_base_ms
        self.boot_ms = boot_ms
        self.out: list[OutFrame] = []
        self.executed: list[Executed] = []
        self.refused: list[Refused] = []
        self.mode_changes: list[tuple[int, Mode, str]] = []
        self.storage: dict[int, bytes] = {STORE_BOOT_COUNTER:
                                          (timestamp_base_ms >> 32).to_bytes(4, "little")}
        if key is not None:
            self.storage[STORE_KEY] = bytes(key)
        self._error: BaseException | None = None
        self._lib = load_library(sanitize)
        self._info = (DatagramDecoder(None, max_age_ms=None) if datagram
                      else StreamDecoder(None, max_age_ms=None))
        self._state = ctypes.create_string_buffer(self._lib.fw_host_sizeof())
        self._cbs = self._callbacks()
        self._hal = FwHal(None, *self._cbs)
        cfg = config_for(settings, datagram)
        if not self._lib.fw_init(self._state, ctypes.byref(cfg), ctypes.byref(self._hal),
                                 boot_id & 0xFFFF_FFFF, boot_ms & 0xFFFF_FFFF):
            raise ValueError(f"the C firmware refuses these settings: {settings}")
        self._raise()

    # ------------------------------------------------------------------ the emulated HAL
    def _guard(self, fn: Callable[..., Any], default: Any) -> Callable[..., Any]:
        def call(*args: Any) -> Any:
            try:
                return fn(*args)
            except BaseException as e:     # re-raised once the C call returns
                if self._error is None:
                    self._error = e
                return default
        return call

    def _callbacks(self) -> tuple[Any, ...]:
        hal = self.hal

        def millis(_ctx: Any) -> int:
            return 0                       # the emulator passes time in; fw_poll is not used

        def adc(_ctx: Any, t: int) -> int:
            return max(-(1 << 31), min((1 << 31) - 1, int(hal.read_adc(t))))

        def drive(_ctx: Any, speed: float, curv: float) -> None:
            hal.set_drive(speed, curv)

        def write(_ctx: Any, p: Any, n: int) -> None:
            data = ctypes.string_at(p, n)
            frames = self._info.feed(data, 0)
            if len(frames) != 1:
                raise RuntimeError(f"the C firmware sent an invalid frame: {data.hex(' ')}")
            self.out.append(OutFrame(data, frames[0].msg, frames[0].seq))

        def read(_ctx: Any, _p: Any, _n: int) -> int:
            return 0

        def count(_ctx: Any) -> int:
            return max(0, min(0xFFFF_FFFF, int(hal.collision_count())))

        def contact(_ctx: Any) -> bool:
            return bool(hal.in_contact())

        def battery(_ctx: Any) -> int:
            return max(-(1 << 31), min((1 << 31) - 1, int(hal.battery_mv())))

        def sread(_ctx: Any, item: int, p: Any, n: int) -> bool:
            v = self.storage.get(item)
            if v is None or len(v) != n:
                return False
            ctypes.memmove(p, v, n)
            return True

        def swrite(_ctx: Any, item: int, p: Any, n: int) -> None:
            self.storage[item] = ctypes.string_at(p, n)

        def i16(v: int) -> int:
            return v - 0x10000 if v >= 0x8000 else v

        def trace(_ctx: Any, kind: int, t: int, a: int, b: int, c: int, d: int) -> None:
            if kind == TRACE_EXECUTED:
                speed, curv = self.drive
                self.executed.append(Executed(t, a, i16(c) / 100_000, i16(d) / 100, curv,
                                              speed, b))
            elif kind == TRACE_MODE:
                self.mode_changes.append((t, Mode(a), _WHY[b].format(id=c)))
            elif kind == TRACE_REFUSED:
                self.refused.append(Refused(t, a, b, c if d else None))

        g = self._guard
        return (_MILLIS(g(millis, 0)), _ADC(g(adc, 0)), _DRIVE(g(drive, None)),
                _WRITE(g(write, None)), _READ(g(read, 0)), _COUNT(g(count, 0)),
                _BOOL(g(contact, False)), _I32(g(battery, 0)), _SREAD(g(sread, False)),
                _SWRITE(g(swrite, None)), _TRACE(g(trace, None)))

    def _raise(self) -> None:
        if self._error is not None:
            e, self._error = self._error, None
            raise e

    # ------------------------------------------------------------------------- state
    @property
    def mode(self) -> Mode:
        return Mode(self._lib.fw_host_mode(self._state))

    @property
    def last_command_id(self) -> int:
        return int(self._lib.fw_host_last_command_id(self._state))

    @property
    def collisions_seen(self) -> int:
        return int(self._lib.fw_host_collisions_seen(self._state))

    @property
    def drive(self) -> tuple[float, float]:
        """The drive setpoint now: (speed cm/s, curvature 1/cm)."""
        s, k = ctypes.c_double(), ctypes.c_double()
        self._lib.fw_host_drive(self._state, ctypes.byref(s), ctypes.byref(k))
        return (s.value, k.value)

    @property
    def owner(self) -> int:
        """The session that owns the car (0: none; its lease may have expired)."""
        return int(self._lib.fw_host_owner(self._state))

    @property
    def commands_refused(self) -> int:
        """Commands and releases refused since boot (another session held the lease)."""
        return int(self._lib.fw_host_refused(self._state))

    @property
    def estop(self) -> bool:
        """The emergency stop is latched."""
        return bool(self._lib.fw_host_estop(self._state))

    @property
    def stats(self) -> LinkStats:
        """The receiving link's counters as a ``protocol.link.LinkStats`` (a copy)."""
        a = (_U32 * 11)()
        self._lib.fw_host_stats(self._state, a)
        return LinkStats(frames=a[0], crc_errors=a[1], malformed=a[2], unsigned=a[3],
                         bad_signature=a[4], replayed=a[5], stale=a[6], lost=a[7],
                         duplicated=a[8], reordered=a[9], restarts=a[10])

    # ------------------------------------------------------------------------ events
    def receive(self, data: bytes, now_ms: int) -> None:
        """Radio bytes (a chunk of the stream, or one datagram) arrived at ``now_ms``."""
        b = bytes(data)
        self._lib.fw_receive(self._state, b, len(b), int(now_ms) & 0xFFFF_FFFF)
        self._raise()

    def tick(self, now_ms: int) -> None:
        """The timer: run everything due at ``now_ms``."""
        self._lib.fw_tick(self._state, int(now_ms) & 0xFFFF_FFFF)
        self._raise()

    def next_deadline_ms(self) -> int:
        """The next ms at which :meth:`tick` has something to do (absent new radio bytes)."""
        return int(self._lib.fw_next_deadline(self._state))

    def take_output(self) -> list[OutFrame]:
        """The frames produced since the last call, in order."""
        out, self.out = self.out, []
        return out
