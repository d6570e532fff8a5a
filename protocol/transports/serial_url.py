"""Serial transports through pyserial: ``serial:///dev/ttyUSB0?baud=115200``, ``loop://``,
``socket://HOST:PORT`` (connect), and plain device paths (e.g. a pty slave)."""

from __future__ import annotations

import contextlib
import os
import select
from urllib.parse import urlsplit

import serial

try:
    from serial.serialposix import Serial as PosixSerial
except ImportError:  # not a POSIX system
    PosixSerial = None

from protocol.errors import LinkLost, UsageError
from protocol.transports.base import Transport, _query, _strip_query

DEFAULT_BAUD = 115200


class SerialTransport(Transport):
    """A byte stream over any pyserial port. ``read`` returns what is available after waiting
    up to ``timeout_s`` for the first byte; I/O errors and a vanished device raise LinkLost."""

    datagram = False

    def __init__(self, url: str) -> None:
        self.url = url
        q = _query(url) if "?" in url else {}
        try:
            baud = int(q.get("baud", DEFAULT_BAUD))
        except ValueError:
            raise UsageError(f"{url}: baud={q.get('baud')!r} is not an integer") from None
        if baud <= 0:
            raise UsageError(f"{url}: baud must be positive")
        target = _strip_query(url, {"baud"})
        if target.lower().startswith("serial://"):
            target = urlsplit(target).path
            if not target:
                raise UsageError(f"{url}: serial URL needs a device path, e.g. "
                                 "serial:///dev/ttyUSB0")
        self._timeout: float | None = 0.0
        try:
            port = serial.serial_for_url(target, baudrate=baud, timeout=0.0, do_not_open=True)
            # pyserial's open() flushes the input; a fast peer's first bytes (socket://: sent
            # right after accept) would be lost. The decoder resynchronizes by itself.
            port.reset_input_buffer = lambda: None
            port._reset_input_buffer = lambda: None  # PosixSerial.open() calls this one
            port.open()
        except ValueError as e:
            raise UsageError(f"{url}: {e}") from None
        except (serial.SerialException, OSError) as e:
            raise LinkLost(f"{url}: cannot open: {e}") from None
        self._port = port
        # A POSIX device (tty, pty slave): read its descriptor directly (one select + read).
        self._fd: int | None = (port.fd if PosixSerial is not None and isinstance(port, PosixSerial)
                                else None)
        self._closed = False

    def _set_timeout(self, t: float) -> None:
        if t != self._timeout:
            self._port.timeout = t
            self._timeout = t

    def read(self, timeout_s: float) -> bytes:
        if self._closed:
            raise UsageError(f"{self.url}: read after close")
        port = self._port
        fd = self._fd
        try:
            if fd is not None:
                r, _, _ = select.select([fd], [], [], max(0.0, float(timeout_s)))
                if not r:
                    return b""
                data = os.read(fd, 4096)
                if not data:
                    raise LinkLost(f"{self.url}: device closed (end of file)")
                return data
            self._set_timeout(max(0.0, float(timeout_s)))
            first = port.read(1)
            if not first:
                return b""
            self._set_timeout(0.0)
            return bytes(first) + bytes(port.read(65536))
        except InterruptedError:
            return b""
        except (serial.SerialException, OSError) as e:
            raise LinkLost(f"{self.url}: {e}") from None

    def write(self, data: bytes) -> None:
        if self._closed:
            raise UsageError(f"{self.url}: write after close")
        try:
            self._port.write(data)
        except (serial.SerialException, OSError) as e:
            raise LinkLost(f"{self.url}: {e}") from None

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        with contextlib.suppress(serial.SerialException, OSError):
            self._port.close()
