"""``firmware-sim --lockstep``: the World served over stdin/stdout, for a client in another
process (``groundstation sim``) that must not import ``firmware_sim``.

Every message in both directions is ``u32 length (LE) | u8 kind | payload`` where ``length``
counts the kind byte and the payload. Integers little-endian. See docs/emulator.md.

client -> server
  0x01 STEP   u32 advance_ms | u8 want (bit 0: a camera frame, bit 1: truth JSON, bit 2:
              the frame raw (gray uint8, row-major) instead of JPEG)
              | u32 n | n radio bytes to the car
  0x02 PLACE  f64 x_cm | f64 y_cm | f64 theta_deg              (teleport, at rest)
  0x03 QUIT
  0x04 MAP    UTF-8 path of a file of at least width * height bytes (best on a RAM file
              system) that the server maps: a STEP with want bit 3 (and bit 2) then writes the
              raw frame there instead of into the STEPPED message (frame blob empty, stamp
              "shared": true, "slot": the frame's slot), so that no frame crosses the pipe.
              A file of 2 * width * height bytes or more holds two frame slots (slot i at
              byte i * width * height), used in turn: while the client reads the frame of one
              slot the server prepares the next frame's background, lighting and noise in the
              other (the car is drawn into it at the next STEP), so the client must be done
              with a frame by the STEP after next. A smaller file: one slot (0)
server -> client
  0x10 READY  u32 exchange version (1) | UTF-8 JSON (link, camera resolution, car limits)
  0x11 STEPPED u64 t_ms | u32 n | n radio bytes from the car | u32 m | m bytes JPEG
              | u32 k | k bytes UTF-8 JSON truth | u32 j | j bytes UTF-8 JSON frame stamp
              {"t_ms": capture time, "n": frame number, "format": "jpeg" or "gray8",
              "shape": [height, width]} (j = 0 without a frame; clients that read only the
              first three blobs keep working)
  0x12 PLACED u64 t_ms
  0x14 MAPPED u64 t_ms
  0x13 BYE    UTF-8 JSON final truth
  0x1F ERROR  UTF-8 one-line reason (the server then exits with status 2)

A spare (``python -m firmware_sim.spare``): a process that has imported the
emulator (numpy, OpenCV, the camera, the firmware's bindings) and waits for its options:
``0x05 ARGS`` UTF-8 JSON list of ``firmware-sim`` options (those after ``--lockstep``), the
only message it reads before it is ``firmware-sim --lockstep OPTIONS`` (READY follows; end of
input before ARGS: it exits 0). A client that runs mission after mission starts the next
one's emulator while the current one runs, so that the next setup waits only for the World.

STEP semantics: the radio bytes enter the car's downlink at the current time t; the world
advances to t + advance_ms; STEPPED carries the bytes that reached the ground station during
(t, t + advance_ms] (stream framing: COBS frames with 0x00 delimiters, as on a serial port),
the newest camera frame that has reached the ground station by t + advance_ms if asked for
(m = 0 otherwise or when none arrived: with the camera's latency and drops a frame is captured
earlier than it is delivered, and its stamp says when), the truth if asked for.
"""

from __future__ import annotations

import contextlib
import json
import math
import mmap
import struct
from typing import IO, Any

import numpy as np

from firmware_sim.world import World

VERSION = 1
STEP, PLACE, QUIT, MAP, ARGS = 0x01, 0x02, 0x03, 0x04, 0x05
#: The longest STEP, ms: the world advances in 1 ms ticks, so a step is bounded (a 2^32 - 1 ms
#: STEP would run for hours); the ground station steps by tens of ms.
MAX_STEP_MS = 10_000
READY, STEPPED, PLACED, BYE, MAPPED, ERROR = 0x10, 0x11, 0x12, 0x13, 0x14, 0x1F
WANT_FRAME, WANT_TRUTH, WANT_RAW, WANT_SHARED = 0x01, 0x02, 0x04, 0x08
MAX_MESSAGE = 16 * 1024 * 1024


class LockstepError(Exception):
    pass


def _read_exact(fh: IO[bytes], n: int) -> bytes:
    buf = b""
    while len(buf) < n:
        chunk = fh.read(n - len(buf))
        if not chunk:
            raise EOFError
        buf += chunk
    return buf


def read_message(fh: IO[bytes]) -> tuple[int, bytes]:
    (n,) = struct.unpack("<I", _read_exact(fh, 4))
    if not 1 <= n <= MAX_MESSAGE:
        raise LockstepError(f"message length {n} out of range 1..{MAX_MESSAGE}")
    body = _read_exact(fh, n)
    return body[0], body[1:]


def write_message(fh: IO[bytes], kind: int, payload: bytes = b"") -> None:
    fh.write(struct.pack("<IB", len(payload) + 1, kind) + payload)
    fh.flush()


def _blob(b: bytes) -> bytes:
    return struct.pack("<I", len(b)) + b


def serve(world: World, fin: IO[bytes], fout: IO[bytes]) -> int:
    """Serve until QUIT or end of input; returns the process exit status."""
    info: dict[str, Any] = {
        "link": "stream", "signed": world.settings.key is not None,
        "camera": None if world.camera is None else list(world.camera.size),
        "car": {"min_turning_radius": world.fw_settings.min_turning_radius,
                "max_speed": world.fw_settings.max_speed},
        "start": list(world.vehicle.pose)}
    write_message(fout, READY, struct.pack("<I", VERSION) + json.dumps(info).encode())
    shared: mmap.mmap | None = None
    slots: list[np.ndarray] = []     # the mapped file's frame slots, (H, W) uint8 views
    handed = -1                      # the slot of the frame the client got last
    advances: list[int] = []         # the last STEPs' advances (ms), to guess the next one
    try:
        while True:
            try:
                kind, p = read_message(fin)
            except EOFError:
                return 0
            if kind == STEP:
                if len(p) < 9:
                    raise LockstepError(f"STEP payload of {len(p)} bytes, need >= 9")
                adv, want, n = struct.unpack_from("<IBI", p)
                if len(p) != 9 + n:
                    raise LockstepError(f"STEP says {n} radio bytes, carries {len(p) - 9}")
                if adv > MAX_STEP_MS:
                    raise LockstepError(f"STEP of {adv} ms: at most {MAX_STEP_MS} ms a step")
                world.send_to_car(p[9:])
                world.step(adv)
                advances = [*advances[-2:], adv]
                radio = world.read_from_car()
                jpg, meta = b"", b""
                into_slot = bool(want & WANT_FRAME and want & WANT_RAW and want & WANT_SHARED)
                if into_slot and shared is None:
                    raise LockstepError("STEP wants a shared frame before MAP")
                if want & WANT_FRAME and world.camera:
                    nxt = (handed + 1) % max(1, len(slots))
                    cap = world.camera_frame(out=slots[nxt] if into_slot else None)
                    if cap is not None:
                        img = cap[0]
                        raw = bool(want & WANT_RAW)
                        stamp: dict[str, Any] = {"t_ms": cap[1], "n": cap[2],
                                                 "format": "gray8" if raw else "jpeg",
                                                 "shape": list(img.shape[:2])}
                        if into_slot:     # rendered straight into the slot
                            stamp["shared"] = True
                            stamp["slot"] = handed = nxt
                        elif raw:       # the rendered bytes as they are (no JPEG)
                            jpg = img.tobytes()
                        else:
                            jpg = world.camera.encode_jpeg(img)
                        meta = json.dumps(stamp).encode()
                truth = json.dumps(world.truth_now()).encode() if want & WANT_TRUTH else b""
                write_message(fout, STEPPED, struct.pack("<Q", world.t_ms) + _blob(radio)
                              + _blob(jpg) + _blob(truth) + _blob(meta))
                if into_slot and len(slots) == 2 and world.camera is not None:
                    _prefill_next(world, slots[(handed + 1) % 2], advances)
            elif kind == PLACE:
                if len(p) != 24:
                    raise LockstepError(f"PLACE payload of {len(p)} bytes, need 24")
                x, y, th = struct.unpack("<ddd", p)
                try:
                    world.place(x, y, math.radians(th))
                except ValueError as e:
                    raise LockstepError(str(e)) from None
                write_message(fout, PLACED, struct.pack("<Q", world.t_ms))
            elif kind == MAP:
                if world.camera is not None:
                    world.camera.forget_prefilled()     # they hold views of the old map
                slots, handed = [], -1
                shared = _map(world, p, shared)
                slots = _slots(world, shared)
                write_message(fout, MAPPED, struct.pack("<Q", world.t_ms))
            elif kind == QUIT:
                write_message(fout, BYE, json.dumps(world.truth_now()).encode())
                return 0
            else:
                raise LockstepError(f"unknown message kind 0x{kind:02x}")
    except LockstepError as e:
        write_message(fout, ERROR, str(e).encode())
        return 2
    finally:
        slots = []
        if world.camera is not None:
            world.camera.forget_prefilled()
        if shared is not None:
            with contextlib.suppress(BufferError):     # a frame view may still be alive
                shared.close()


def _prefill_next(world: World, slot: np.ndarray, advances: list[int]) -> None:
    """Prepare ``slot`` for the frame the next STEP will most likely ask for (see
    :meth:`Camera.prefill`): the next advance guessed as the one three STEPs ago (30 fps
    steps of round(k * 1000 / 30) ms repeat 33, 34, 33), else the last one. A wrong guess
    costs only time: the frame is then rendered whole."""
    assert world.camera is not None
    guess = advances[-3] if len(advances) >= 3 else advances[-1]
    t_ms = world.next_frame_ms(world.t_ms + guess)
    if t_ms is not None:
        world.camera.prefill(slot, t_ms / 1000.0)


def _slots(world: World, shared: mmap.mmap) -> list[np.ndarray]:
    """The mapped file's frame slots: (H, W) uint8 views, one or two."""
    assert world.camera is not None
    w, h = world.camera.size
    return [np.frombuffer(shared, np.uint8, count=w * h, offset=i * w * h).reshape(h, w)
            for i in range(min(2, len(shared) // (w * h)))]


def _map(world: World, payload: bytes, old: mmap.mmap | None) -> mmap.mmap:
    """MAP: the client's frame file, mapped (shared, read-write): the whole file when it
    holds two frames, else one frame's bytes."""
    if world.camera is None:
        raise LockstepError("MAP: this world has no camera")
    try:
        path = payload.decode()
    except UnicodeDecodeError:
        raise LockstepError("MAP: the path is not UTF-8") from None
    w, h = world.camera.size
    try:
        with open(path, "r+b") as fh:
            size = fh.seek(0, 2)
            if size < w * h:
                raise LockstepError(f"MAP {path}: smaller than a {w} x {h} frame")
            m = mmap.mmap(fh.fileno(), w * h * (2 if size >= 2 * w * h else 1))
    except OSError as exc:
        raise LockstepError(f"MAP {path}: cannot open ({exc.strerror})") from None
    if old is not None:
        with contextlib.suppress(BufferError):
            old.close()
    return m


class LockstepClient:
    """Reference client (for this package's tests and Python users of the exchange)."""

    def __init__(self, fin: IO[bytes], fout: IO[bytes]) -> None:
        self.fin, self.fout = fin, fout   # fin: server's stdout, fout: server's stdin
        kind, p = read_message(fin)
        if kind != READY:
            raise LockstepError(f"expected READY, got 0x{kind:02x}: {p[:200]!r}")
        (self.version,) = struct.unpack_from("<I", p)
        self.info = json.loads(p[4:])

    def step(self, advance_ms: int, radio: bytes = b"", frame: bool = False,
             truth: bool = False, raw: bool = False
             ) -> tuple[int, bytes, bytes, dict[str, Any] | None]:
        """(t_ms, radio bytes, frame bytes (JPEG, or gray8 rows with ``raw``), truth)."""
        want = ((WANT_FRAME if frame else 0) | (WANT_TRUTH if truth else 0)
                | (WANT_RAW if raw else 0))
        write_message(self.fout, STEP, struct.pack("<IBI", advance_ms, want, len(radio)) + radio)
        kind, p = read_message(self.fin)
        if kind != STEPPED:
            raise LockstepError(f"expected STEPPED, got 0x{kind:02x}: {p[:200]!r}")
        (t,) = struct.unpack_from("<Q", p)
        off = 8
        parts = []
        for _ in range(3):
            (n,) = struct.unpack_from("<I", p, off)
            parts.append(p[off + 4:off + 4 + n])
            off += 4 + n
        return t, parts[0], parts[1], (json.loads(parts[2]) if parts[2] else None)

    def place(self, x: float, y: float, theta_deg: float) -> int:
        write_message(self.fout, PLACE, struct.pack("<ddd", x, y, theta_deg))
        kind, p = read_message(self.fin)
        if kind != PLACED:
            raise LockstepError(f"expected PLACED, got 0x{kind:02x}: {p[:200]!r}")
        return int(struct.unpack("<Q", p)[0])

    def quit(self) -> dict[str, Any]:
        write_message(self.fout, QUIT)
        kind, p = read_message(self.fin)
        if kind != BYE:
            raise LockstepError(f"expected BYE, got 0x{kind:02x}")
        return dict(json.loads(p))
