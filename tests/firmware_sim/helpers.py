"""A minimal ground side for lockstep tests: the protocol codec, nothing of groundstation."""

from __future__ import annotations

from dataclasses import dataclass, field

from firmware_sim.world import World
from protocol.codec import DatagramDecoder, Encoder, Frame, StreamDecoder
from protocol.messages import Command, Estop, Message, Status

SESSION = 0x5E55_1D01


@dataclass
class Ground:
    """One ground session: its own ``session_id``; signed frames bound to the car's boot
    (``bind()`` takes the world's current boot_id, as a ground station does from the car's
    Hello; the decoder follows the car's Hellos by itself)."""

    world: World
    key: bytes | None = None
    datagram: bool = False
    frames: list[Frame] = field(default_factory=list)
    next_id: int = 1
    session_id: int = SESSION

    def __post_init__(self) -> None:
        self.enc = Encoder(self.key, timestamp_base_ms=1_000_000,
                           boot_id=self.world.firmware.boot_id)
        self.dec: StreamDecoder | DatagramDecoder = (
            DatagramDecoder(self.key, follow_hello=True) if self.datagram
            else StreamDecoder(self.key, follow_hello=True))

    def bind(self) -> None:
        """Sign for the car's current boot (after a restart)."""
        self.enc.boot_id = self.world.firmware.boot_id

    def send(self, msg: Message) -> bytes:
        t = self.world.t_ms
        data = self.enc.encode_datagram(msg, t) if self.datagram else self.enc.encode(msg, t)
        self.world.send_to_car(data)
        return data

    def command(self, curvature: float, speed: float, command_id: int | None = None) -> int:
        cid = self.next_id if command_id is None else command_id
        if command_id is None:
            self.next_id = (self.next_id + 1) & 0xFFFF_FFFF
        self.send(Command(self.session_id, cid, curvature, speed))
        return cid

    def estop(self, engage: bool) -> None:
        self.send(Estop(self.session_id, int(engage)))

    def step(self, ms: int) -> list[Frame]:
        self.world.step(ms)
        new: list[Frame] = []
        for chunk in self.world.receive_from_car():
            new.extend(self.dec.feed(chunk, self.world.t_ms))
        self.frames.extend(new)
        return new

    def statuses(self) -> list[Status]:
        return [f.msg for f in self.frames if isinstance(f.msg, Status)]
