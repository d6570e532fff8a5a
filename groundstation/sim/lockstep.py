"""The ground station's side of the emulator's lockstep exchange (``firmware-sim --lockstep``).

The emulator runs as a subprocess; the two meet only as bytes on its stdin/stdout, exactly as
``docs/emulator.md`` describes (this module never imports ``firmware_sim``). Every message is
``u32 length (LE) | u8 kind | payload``, ``length`` counting the kind byte and the payload:

client -> server: ``0x01 STEP u32 advance_ms | u8 want | u32 n | n radio bytes`` (want bit 0:
a frame, bit 1: the truth, bit 2: the frame raw), ``0x02 PLACE f64 x | f64 y | f64 theta_deg``,
``0x03 QUIT``, ``0x04 MAP path`` (a file the server maps; STEP want bit 3: the raw frame is
written there instead of into STEPPED; a file of two frames holds two slots, used in turn, the
stamp's ``slot`` says which), ``0x05 ARGS JSON`` (to a spare, ``python -m
firmware_sim.spare``: the options it then runs ``firmware-sim --lockstep`` with);
server -> client: ``0x10 READY u32 version | JSON``, ``0x11 STEPPED u64 t_ms | blob radio |
blob frame (JPEG, or raw gray8 rows) | blob truth-json | blob frame-stamp-json``,
``0x12 PLACED u64 t_ms``, ``0x13 BYE JSON``, ``0x14 MAPPED u64 t_ms``, ``0x1F ERROR reason``.
"""

from __future__ import annotations

import atexit
import contextlib
import json
import mmap
import os
import shutil
import struct
import subprocess
import sys
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from typing import IO, Any

import numpy as np

from groundstation.errors import EmulatorError

__all__ = ["LockstepClient", "LockstepError", "Stepped", "firmware_sim_command", "start_spare"]

STEP, PLACE, QUIT, MAP, ARGS = 0x01, 0x02, 0x03, 0x04, 0x05
READY, STEPPED, PLACED, BYE, MAPPED, ERROR = 0x10, 0x11, 0x12, 0x13, 0x14, 0x1F
WANT_FRAME, WANT_TRUTH, WANT_RAW, WANT_SHARED = 0x01, 0x02, 0x04, 0x08
MAX_MESSAGE = 64 * 1024 * 1024
VERSION = 1


class LockstepError(EmulatorError):
    """The emulator refused a request, died, or sent something this client cannot read."""


@dataclass(frozen=True)
class Stepped:
    """One STEPPED answer. ``jpeg`` holds the frame's bytes: JPEG, or with ``raw_shape``
    (height, width) the gray uint8 rows as rendered (asked for with ``step(raw=True)``);
    ``pixels`` the frame read from the shared frame file (``map_frames``), (H, W) uint8."""

    t_ms: int
    radio: bytes
    jpeg: bytes
    truth: dict[str, Any] | None
    frame_t_ms: int | None = None     # the frame's capture time (emulator ms), if stamped
    frame_n: int | None = None        # the camera's frame number (gaps: dropped frames)
    raw_shape: tuple[int, int] | None = None
    pixels: np.ndarray | None = None

    def image(self) -> np.ndarray | None:
        """The frame as a gray uint8 image (H, W) (the shared frame, a read-only view of the
        raw bytes, or the decoded JPEG); None without a frame or when the JPEG does not
        decode."""
        if self.pixels is not None:
            return self.pixels
        if not self.jpeg:
            return None
        if self.raw_shape is not None:
            h, w = self.raw_shape
            if len(self.jpeg) != h * w:
                raise LockstepError(f"firmware-sim: raw frame of {len(self.jpeg)} bytes, "
                                    f"stamp says {h} x {w}")
            return np.frombuffer(self.jpeg, np.uint8).reshape(h, w)
        import cv2

        img = cv2.imdecode(np.frombuffer(self.jpeg, np.uint8), cv2.IMREAD_GRAYSCALE)
        return None if img is None else np.asarray(img)


def firmware_sim_command() -> list[str]:
    """How to start ``firmware-sim``: the console script beside this Python, else on PATH,
    else ``python -c`` on its entry point."""
    here = os.path.join(os.path.dirname(sys.executable), "firmware-sim")
    if os.path.exists(here):
        return [here]
    found = shutil.which("firmware-sim")
    if found:
        return [found]
    return [sys.executable, "-c", "import sys; from firmware_sim.cli import main; "
            "sys.exit(main())"]


#: a started spare emulator (its imports done, waiting for ARGS), by where it was started
#: (Python, PYTHONPATH, working folder: relative paths in the options must mean the same)
_spare: tuple[tuple[str, str, str], subprocess.Popen[bytes], IO[bytes]] | None = None


def _spare_key() -> tuple[str, str, str]:
    return sys.executable, os.environ.get("PYTHONPATH", ""), os.getcwd()


def start_spare() -> None:
    """Start an emulator for the next :class:`LockstepClient` now (``python -m
    firmware_sim.spare``): it imports everything while the caller works, and the
    next client hands it its options instead of starting a process (``docs/emulator.md``).
    At most one; one left unused ends with this process (its stdin closes)."""
    global _spare
    if _spare is not None and (_spare[0] != _spare_key() or _spare[1].poll() is not None):
        _end_spare()
    if _spare is not None:
        return
    err = tempfile.TemporaryFile()  # noqa: SIM115 (handed to the client that takes it)
    proc = subprocess.Popen([sys.executable, "-m", "firmware_sim.spare"],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=err)
    _spare = (_spare_key(), proc, err)


def _take_spare() -> tuple[subprocess.Popen[bytes], IO[bytes]] | None:
    global _spare
    if _spare is None:
        return None
    key, proc, err = _spare
    if key != _spare_key() or proc.poll() is not None:
        _end_spare()
        return None
    _spare = None
    return proc, err


@atexit.register
def _end_spare() -> None:
    """End an unused spare (its stdin closed: it exits at once)."""
    global _spare
    if _spare is None:
        return
    _, proc, err = _spare
    _spare = None
    for fh in (proc.stdin, proc.stdout):
        with contextlib.suppress(OSError):
            if fh is not None:
                fh.close()
    try:
        proc.wait(timeout=5.0)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
    err.close()


def _read_exact(fh: IO[bytes], n: int) -> bytes:
    buf = bytearray()
    while len(buf) < n:
        chunk = fh.read(n - len(buf))
        if not chunk:
            raise EOFError
        buf += chunk
    return bytes(buf)


class LockstepClient:
    """Starts ``firmware-sim --lockstep ARGS`` and drives it.

    ``args`` are the emulator's own options (``--arena``, ``--floor``, ``--start``, ...).
    Use as a context manager; :meth:`close` ends the process (QUIT, then kill). With
    ``wait_ready=False`` the constructor only starts the process (its imports and its World
    build then overlap the caller's own work) and :meth:`ready` reads its READY.
    ``use_spare``: take the spare that :func:`start_spare` started (same Python, PYTHONPATH
    and working folder; ``stderr`` None), if there is one, instead of a new process: it then
    only builds the World.
    """

    def __init__(self, args: Sequence[str], *, stderr: IO[bytes] | int | None = None,
                 wait_ready: bool = True, use_spare: bool = False) -> None:
        cmd = [*firmware_sim_command(), "--lockstep", *args]
        taken = _take_spare() if use_spare and stderr is None else None
        self.spare = taken is not None      # a spare's imports were done beforehand
        if taken is not None:
            self.proc, errfile = taken
            self._errfile: IO[bytes] | None = errfile
        else:
            # stderr to a file (never a pipe nobody reads, which could fill and block it)
            self._errfile = (tempfile.TemporaryFile()  # noqa: SIM115 (closed in close())
                             if stderr is None else None)
            self.proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                         stderr=self._errfile if stderr is None else stderr)
        assert self.proc.stdin is not None and self.proc.stdout is not None
        self._in = self.proc.stdout
        self._out = self.proc.stdin
        self.final_truth: dict[str, Any] | None = None
        self._frames: mmap.mmap | None = None
        self._frames_path: str | None = None
        self._frames_shape = (0, 0)
        self._frames_slots = 0
        self._slot_views: list[np.ndarray] = []
        self.version = 0
        self.info: dict[str, Any] = {}
        self._ready = False
        if taken is not None:
            self._write(ARGS, json.dumps([str(a) for a in args]).encode())
        if wait_ready:
            self.ready()

    def ready(self) -> None:
        """Wait for the emulator's READY (once; the constructor does it by default)."""
        if self._ready:
            return
        kind, p = self._read()
        if kind != READY or len(p) < 4:
            raise LockstepError(f"firmware-sim: expected READY, got kind 0x{kind:02x}")
        (self.version,) = struct.unpack_from("<I", p)
        if self.version != VERSION:
            raise LockstepError(f"firmware-sim speaks lockstep version {self.version}, "
                                f"this ground station {VERSION}")
        self.info = json.loads(p[4:].decode())
        self._ready = True

    # ------------------------------------------------------------------ framing
    def _died(self) -> LockstepError:
        err = b""
        if self._errfile is not None:
            try:
                self.proc.wait(timeout=5.0)
                self._errfile.seek(0)
                err = self._errfile.read()
            except (subprocess.TimeoutExpired, OSError, ValueError):
                pass
        lines = [ln for ln in err.decode(errors="replace").splitlines() if ln.strip()]
        return LockstepError(lines[-1] if lines else
                             f"firmware-sim exited (status {self.proc.poll()})")

    def _read(self) -> tuple[int, bytes]:
        try:
            (n,) = struct.unpack("<I", _read_exact(self._in, 4))
            if not 1 <= n <= MAX_MESSAGE:
                raise LockstepError(f"firmware-sim: message length {n} out of range")
            body = _read_exact(self._in, n)
        except EOFError:
            raise self._died() from None
        kind = body[0]
        if kind == ERROR:
            raise LockstepError(f"firmware-sim: {body[1:].decode(errors='replace')}")
        return kind, body[1:]

    def _write(self, kind: int, payload: bytes = b"") -> None:
        try:
            self._out.write(struct.pack("<IB", len(payload) + 1, kind) + payload)
            self._out.flush()
        except (BrokenPipeError, OSError):
            raise self._died() from None

    # ------------------------------------------------------------------ requests
    def step(self, advance_ms: int, radio: bytes = b"", *, frame: bool = False,
             truth: bool = False, raw: bool = False, view: bool = False) -> Stepped:
        """Radio bytes enter the car now; the world advances ``advance_ms``; returns what
        reached the ground station meanwhile, the camera frame (JPEG; with ``raw`` the
        rendered gray bytes, no encode or decode) and the truth. ``view``: a shared frame
        (``map_frames``) comes as a read-only view of its slot instead of a copy, valid until
        the step after next (the emulator renders the next frame into the other slot and
        the one after into this one); for a caller that is done with each frame at once."""
        want = ((WANT_FRAME if frame else 0) | (WANT_TRUTH if truth else 0)
                | (WANT_RAW if raw else 0)
                | (WANT_SHARED if raw and self._frames is not None else 0))
        self._write(STEP, struct.pack("<IBI", int(advance_ms), want, len(radio)) + radio)
        kind, p = self._read()
        if kind != STEPPED:
            raise LockstepError(f"firmware-sim: expected STEPPED, got kind 0x{kind:02x}")
        (t,) = struct.unpack_from("<Q", p)
        off = 8
        parts: list[bytes] = []
        for _ in range(3):
            (n,) = struct.unpack_from("<I", p, off)
            parts.append(p[off + 4:off + 4 + n])
            off += 4 + n
        stamp: dict[str, Any] = {}
        if off + 4 <= len(p):                       # optional: the frame's stamp
            (n,) = struct.unpack_from("<I", p, off)
            if n:
                stamp = json.loads(p[off + 4:off + 4 + n])
        shape = stamp.get("shape") if stamp.get("format") == "gray8" else None
        pixels = None
        if stamp.get("shared") and self._frames is not None:
            slot = int(stamp.get("slot", 0))
            if not 0 <= slot < self._frames_slots:
                raise LockstepError(f"firmware-sim: frame in slot {slot}, the file has "
                                    f"{self._frames_slots}")
            pixels = self._slot_views[slot]
            if not view:    # a copy: the emulator writes later frames into the same file
                pixels = pixels.copy()
        return Stepped(int(t), parts[0], parts[1], json.loads(parts[2]) if parts[2] else None,
                       stamp.get("t_ms"), stamp.get("n"),
                       None if shape is None else (int(shape[0]), int(shape[1])), pixels)

    def map_frames(self, slots: int = 2) -> bool:
        """Share a frame file with the emulator (on a RAM file system when there is one), so
        that ``step(raw=True)`` frames are written there instead of crossing the pipe (a
        1280 x 720 frame is 0.9 MB). ``slots`` 2: room for two frames, which the emulator
        uses in turn, preparing the next frame while this side reads the current one; 1: one
        frame. False when the emulator has no camera."""
        cam = self.info.get("camera")
        if not cam:
            return False
        if slots not in (1, 2):
            raise ValueError(f"map_frames: slots must be 1 or 2, not {slots}")
        w, h = int(cam[0]), int(cam[1])
        shm = "/dev/shm"
        fd, path = tempfile.mkstemp(prefix="gs-lockstep-", suffix=".gray",
                                    dir=shm if os.path.isdir(shm) else None)
        try:
            os.ftruncate(fd, slots * w * h)
            self._frames = mmap.mmap(fd, slots * w * h, access=mmap.ACCESS_READ)
        finally:
            os.close(fd)
        self._frames_path = path
        self._frames_shape = (h, w)
        self._frames_slots = slots
        self._slot_views = [np.frombuffer(self._frames, np.uint8, count=w * h,
                                          offset=i * w * h).reshape(h, w)
                            for i in range(slots)]
        self._write(MAP, path.encode())
        kind, _ = self._read()
        if kind != MAPPED:
            raise LockstepError(f"firmware-sim: expected MAPPED, got kind 0x{kind:02x}")
        return True

    def place(self, x: float, y: float, theta_deg: float) -> int:
        """Teleport the car (at rest); returns the world time in ms."""
        self._write(PLACE, struct.pack("<ddd", x, y, theta_deg))
        kind, p = self._read()
        if kind != PLACED:
            raise LockstepError(f"firmware-sim: expected PLACED, got kind 0x{kind:02x}")
        return int(struct.unpack("<Q", p)[0])

    def quit(self) -> dict[str, Any]:
        """End the session; returns the emulator's final truth."""
        self._write(QUIT)
        kind, p = self._read()
        if kind != BYE:
            raise LockstepError(f"firmware-sim: expected BYE, got kind 0x{kind:02x}")
        self.final_truth = dict(json.loads(p.decode()))
        return self.final_truth

    def close(self) -> None:
        if self.proc.poll() is None:
            try:
                if self.final_truth is None and self._ready:
                    self.quit()
            except LockstepError:
                pass
            with contextlib.suppress(OSError):
                self._out.close()
            try:
                self.proc.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        for fh in (self.proc.stdout, self._errfile):
            if fh is not None:
                fh.close()
        self._slot_views = []
        if self._frames is not None:
            with contextlib.suppress(BufferError):
                self._frames.close()
            self._frames = None
        if self._frames_path is not None:
            with contextlib.suppress(OSError):
                os.unlink(self._frames_path)
            self._frames_path = None

    def __enter__(self) -> LockstepClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
