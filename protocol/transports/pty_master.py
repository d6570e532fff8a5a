"""``pty://``: create a pseudo-terminal and serve its master side.

The other side opens ``transport.slave_path`` as a serial port (``open_transport(path)``).
Closing this transport closes the master, which the slave side sees as LinkLost. The master
keeps its own slave descriptor open, so it does not see EIO before a peer has opened the slave.
"""

from __future__ import annotations

import contextlib
import errno
import os
import select
import tty

from protocol.errors import LinkLost, UsageError
from protocol.transports import Transport


class PtyMasterTransport(Transport):
    """Master side of a fresh pty, in raw mode. ``slave_path`` is the device to hand over."""

    datagram = False

    def __init__(self, url: str = "pty://") -> None:
        self.url = url
        self.master_fd, self._slave_fd = os.openpty()
        tty.setraw(self._slave_fd)
        self.slave_path = os.ttyname(self._slave_fd)
        self._closed = False

    def read(self, timeout_s: float) -> bytes:
        if self._closed:
            raise UsageError(f"{self.url}: read after close")
        try:
            r, _, _ = select.select([self.master_fd], [], [], max(0.0, timeout_s))
            if not r:
                return b""
            data = os.read(self.master_fd, 4096)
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
        try:
            while view:
                n = os.write(self.master_fd, view)
                view = view[n:]
        except OSError as e:
            raise LinkLost(f"{self.url} ({self.slave_path}): {e}") from None

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for fd in (self.master_fd, self._slave_fd):
            with contextlib.suppress(OSError):
                os.close(fd)
