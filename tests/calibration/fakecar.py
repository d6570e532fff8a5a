"""A stand-in car for the collect tests: the real protocol encoder on a real transport,
readings from a known curve of whatever gray the test's "user" has put it on."""

from __future__ import annotations

import re
import select
import threading
import time
from collections.abc import Callable

from protocol.codec import Encoder
from protocol.errors import LinkLost
from protocol.messages import PROTOCOL_VERSION, AdcBatch, Hello, Message
from protocol.transports import Transport

PLACE = re.compile(r"^PLACE patch=(\d+) gray=(\d+)(?: x=([\d.]+) y=([\d.]+))?  \(")


class FakeCar(threading.Thread):
    """Streams ``AdcBatch``es of ``batch`` samples ``period_ms`` apart on the car's own clock
    (which starts at ``clock0_ms``, unrelated to ours). ``reading(gray, k)`` gives sample k."""

    def __init__(
        self,
        transport: Transport,
        reading: Callable[[float, int], int],
        *,
        period_ms: int = 1,
        batch: int = 3,
        car_id: int = 9,
        clock0_ms: int = 777_000,
        fd: int | None = None,
        key: bytes | None = None,
    ) -> None:
        super().__init__(name="fake-car", daemon=True)
        self.transport = transport
        self.reading = reading
        self.period_ms = period_ms
        self.batch = batch
        self.car_id = car_id
        self.clock0_ms = clock0_ms
        self.key = key
        self.fd = fd  # when set, only write when the fd is writable (a pty nobody reads)
        self.gray = 0.0
        self.stop = threading.Event()
        self._k = 0

    def run(self) -> None:
        enc = Encoder(self.key, boot_id=4242)   # signed for its boot (protocol v2)
        start = time.monotonic()

        def car_ms() -> int:
            return self.clock0_ms + int((time.monotonic() - start) * 1000)

        try:
            last_hello = -1e9
            while not self.stop.is_set():
                t0 = car_ms()
                if t0 - last_hello >= 200:  # like the firmware: Hello until someone answers
                    self._write(self._frame(enc, Hello(PROTOCOL_VERSION, self.car_id, 4242), t0))
                    last_hello = t0
                vals = []
                for _ in range(self.batch):
                    vals.append(self.reading(self.gray, self._k))
                    self._k += 1
                msg = AdcBatch(t0, self.period_ms * 1000, tuple(vals))
                # the samples are "taken" over the next batch * period: wait until then
                self.stop.wait(self.batch * self.period_ms / 1000)
                self._write(self._frame(enc, msg, car_ms()))
        except LinkLost:
            return

    def _frame(self, enc: Encoder, msg: Message, now_ms: int) -> bytes:
        if self.transport.datagram:
            return enc.encode_datagram(msg, now_ms)
        return enc.encode(msg, now_ms)

    def _write(self, data: bytes) -> None:
        if self.fd is not None:
            _, w, _ = select.select([], [self.fd], [], 0.05)
            if not w:
                return  # nobody reads: the radio drops it
        self.transport.write(data)
