"""``pty://``: create a pseudo-terminal and serve its master side.

The other side opens ``transport.slave_path`` as a serial port (``open_transport(path)``).
Closing this transport closes the master, which the slave side sees as LinkLost. The master
keeps its own slave descriptor open, so it does not see EIO before a peer has opened the slave.
The master is non-blocking: when nobody reads the slave and the pty's buffer is full, ``write``
waits up to ``write_timeout_s`` and then drops the rest (counted in ``dropped_bytes``), as a
radio does when nobody listens; the peer's decoder resynchronizes on the next frame.
"""

from __future__ import annotations

import contextlib
import errno
import os
import select
import time
import tty

from protocol.errors import LinkLost, UsageError
from protocol.transports.base import Transport


class PtyMasterTransport(Transport):
    """Master side of a fresh pty, in raw mode. ``slave_path`` is the device to hand over."""

    datagram = False

    def __init__(self, url: str = "pty://", write_timeout_s: float = 0.5) -> None:
        self.url = url
        self.master_fd, self._slave_fd = os.openpty()
        tty.setraw(self._slave_fd)
        os.set_blocking(self.master_fd, False)
        self.slave_path = os.ttyname(self._slave_fd)
        self.write_timeout_s = write_timeout_s
        self.dropped_bytes = 0
        self._closed = False

    def read(self, timeout_s: float) -> bytes:
        if self._closed:
            raise UsageError(f"{self.url}: read after close")
        try:
            r, _, _ = select.select([self.master_fd], [], [], max(0.0, timeout_s))
            if not r:
                return b""
            data = os.read(self.master_fd, 4096)
        except (BlockingIOError, InterruptedError):
            return b""
        except OSError as e:
            if e.errno == errno.EINTR:
                return b""
            raise LinkLost(f"{self.url} ({self.slave_path}): {e}") from None
        if not data:
            raise LinkLost(f"{self.url} ({self.slave_path}): end of file")
        return data

    def write(self, data: bytes) -> None:
        if self._closed:
            raise UsageError(f"{self.url}: write after close")
        view = memoryview(data)
        fd = self.master_fd
        deadline: float | None = None
        while view:
            try:
                n = os.write(fd, view)
                view = view[n:]
            except (BlockingIOError, InterruptedError):
                now = time.monotonic()
                if deadline is None:
                    deadline = now + self.write_timeout_s
                if now >= deadline:
                    self.dropped_bytes += len(view)
                    return
                select.select([], [fd], [], deadline - now)
            except OSError as e:
                raise LinkLost(f"{self.url} ({self.slave_path}): {e}") from None

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for fd in (self.master_fd, self._slave_fd):
            with contextlib.suppress(OSError):
                os.close(fd)
