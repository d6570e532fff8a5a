"""A minimal ground side for lockstep tests: the protocol codec, nothing of groundstation."""

from __future__ import annotations

from dataclasses import dataclass, field

from firmware_sim.world import World
from protocol.codec import DatagramDecoder, Encoder, Frame, StreamDecoder
from protocol.messages import Command, Message, Status


@dataclass
class Ground:
    world: World
    key: bytes | None = None
    datagram: bool = False
    frames: list[Frame] = field(default_factory=list)
    next_id: int = 1

    def __post_init__(self) -> None:
        self.enc = Encoder(self.key, timestamp_base_ms=1_000_000)
        self.dec: StreamDecoder | DatagramDecoder = (
            DatagramDecoder(self.key) if self.datagram else StreamDecoder(self.key))

    def send(self, msg: Message) -> None:
        t = self.world.t_ms
        data = self.enc.encode_datagram(msg, t) if self.datagram else self.enc.encode(msg, t)
        self.world.send_to_car(data)

    def command(self, curvature: float, speed: float, command_id: int | None = None) -> int:
        cid = self.next_id if command_id is None else command_id
        if command_id is None:
            self.next_id += 1
        self.send(Command(cid, curvature, speed))
        return cid

    def step(self, ms: int) -> list[Frame]:
        self.world.step(ms)
        new: list[Frame] = []
        for chunk in self.world.receive_from_car():
            new.extend(self.dec.feed(chunk, self.world.t_ms))
        self.frames.extend(new)
        return new

    def statuses(self) -> list[Status]:
        return [f.msg for f in self.frames if isinstance(f.msg, Status)]
