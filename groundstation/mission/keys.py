"""Terminal keys for the operator during ``run`` and ``demo`` (when stdin is a terminal):

- space: emergency stop (latched in the car: it holds until released);
- r: release the emergency stop (the mission resumes);
- q: emergency stop and quit (the car stays latched).

A reader thread puts the C-break-mode key presses on ``requests`` as "stop", "release" and
"quit"; the control loop acts on them. The terminal's settings are restored on
:meth:`TerminalKeys.close` (and when the thread ends).
"""

from __future__ import annotations

import contextlib
import os
import queue
import select
import threading
from typing import Any, TextIO

__all__ = ["KEYS", "TerminalKeys"]

KEYS = {" ": "stop", "r": "release", "R": "release", "q": "quit", "Q": "quit"}
HELP = "keys: space = emergency stop, r = release it, q = stop and quit"


class TerminalKeys:
    """Reads operator keys from ``stream`` (a tty) in a daemon thread."""

    def __init__(self, stream: TextIO) -> None:
        self.requests: queue.Queue[str] = queue.Queue()
        self.fd = stream.fileno()
        self._stop = threading.Event()
        self._old: Any = None
        self._thread = threading.Thread(target=self._run, name="keys", daemon=True)

    @classmethod
    def open_if_tty(cls, stream: TextIO | None) -> TerminalKeys | None:
        """A started reader when ``stream`` is a terminal, else None."""
        try:
            if stream is None or not stream.isatty():
                return None
        except (ValueError, OSError):
            return None
        keys = cls(stream)
        keys.start()
        return keys

    def start(self) -> None:
        import termios
        import tty

        with contextlib.suppress(termios.error):
            self._old = termios.tcgetattr(self.fd)
            tty.setcbreak(self.fd)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([self.fd], [], [], 0.1)
                if not ready:
                    continue
                data = os.read(self.fd, 16)
            except (OSError, ValueError):
                return
            if not data:
                return
            for ch in data.decode("utf-8", "replace"):
                req = KEYS.get(ch)
                if req is not None:
                    self.requests.put(req)

    def close(self) -> None:
        import termios

        self._stop.set()
        self._thread.join(timeout=1.0)
        if self._old is not None:
            with contextlib.suppress(termios.error, OSError):
                termios.tcsetattr(self.fd, termios.TCSADRAIN, self._old)
            self._old = None
