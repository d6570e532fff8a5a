"""Command line of the protocol package (``python -m protocol``).

- ``examples``: one JSON line per message type, ``{"type": "AdcBatch", ...fields}``;
- ``encode``: JSON lines on stdin -> framed stream bytes on stdout (seq assigned in order, or
  taken from a ``seq`` key when the line has one, so that ``decode | encode`` is exact too);
  signed frames (``--key-file``) are bound to ``--boot-id`` (the car's boot; Hello uses 0);
- ``decode [FILE] [--link URL]``: stream bytes (file, stdin or a live link) -> one JSON line per
  valid frame on stdout (as ``examples`` plus ``seq``), then one JSON line of link statistics on
  stderr; signed frames are verified with the binding ``--boot-id``, or (``--follow-hello``,
  the default on a live link as the ground) with the boot_id of the newest Hello;
- ``echo --link URL``: a link test peer (role car by default): answers each valid Ping with a
  Pong and sends every other valid message back; prints one JSON line ``{"ready": ...}`` when
  the link is open (with ``slave_path`` for ``pty://`` and ``address`` for a listener).

Exit status 0 on success, 1 when a live link is lost, 2 on a usage or input error (one line on
stderr naming the line or field; nothing is written to stdout by ``encode`` in that case).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any, BinaryIO

from protocol.codec import DatagramDecoder, Encoder, StreamDecoder
from protocol.errors import Error, LinkLost, UsageError
from protocol.messages import examples, from_dict, to_dict
from protocol.signing import KEY_SIZE

STATS_KEYS = ("frames", "bytes", "crc_errors", "malformed", "lost", "duplicated", "reordered",
              "unsigned", "bad_signature", "replayed", "stale", "restarts")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m protocol",
        description="Inspect the car <-> ground station wire format: print example messages, "
        "encode JSON lines to framed bytes, decode framed bytes to JSON lines.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    sub.add_parser("examples", help="print one JSON line per message type")
    enc = sub.add_parser("encode", help="JSON lines on stdin -> framed stream bytes on stdout")
    enc.add_argument("--key-file", help="sign with this 32-byte key (raw or 64 hex digits)")
    enc.add_argument("--boot-id", type=_boot_id, default=0, metavar="N",
                     help="bind signatures to this car boot_id (decimal or 0x hex; default 0)")
    dec = sub.add_parser("decode", help="framed stream bytes -> one JSON line per valid frame")
    dec.add_argument("file", nargs="?", help="file of stream bytes (default: stdin)")
    dec.add_argument("--link", metavar="URL", help="read from a live link instead of a file")
    dec.add_argument("--role", choices=("ground", "car"), default="ground",
                     help="our end of the link (default: ground)")
    dec.add_argument("--count", type=int, default=0,
                     help="with --link: stop after this many valid frames (0: until link lost)")
    dec.add_argument("--duration", type=float, default=0.0,
                     help="with --link: stop after this many seconds (0: no limit)")
    dec.add_argument("--key-file", help="accept only frames signed with this 32-byte key")
    dec.add_argument("--boot-id", type=_boot_id, default=0, metavar="N",
                     help="verify signatures bound to this car boot_id (default 0)")
    dec.add_argument("--follow-hello", action="store_true", default=None,
                     help="rebind to the boot_id of each Hello received (the car's frames; "
                     "default on with --link --role ground)")
    rt = sub.add_parser("router", help="a Zenoh router joining several cars' links "
                        "(prints one JSON line {\"ready\": ...}, runs until killed)")
    rt.add_argument("--listen", default="tcp/127.0.0.1:7447", metavar="ENDPOINT[,ENDPOINT]",
                    help="endpoints to listen on (default tcp/127.0.0.1:7447)")
    echo = sub.add_parser("echo", help="link test peer: Ping -> Pong, anything else echoed")
    echo.add_argument("--link", metavar="URL", required=True, help="transport URL to serve")
    echo.add_argument("--role", choices=("ground", "car"), default="car",
                      help="our end of the link (default: car)")
    echo.add_argument("--count", type=int, default=0,
                      help="exit after answering this many frames (0: until link lost)")
    echo.add_argument("--key-file", help="sign with and accept only this 32-byte key")
    echo.add_argument("--boot-id", type=_boot_id, default=0, metavar="N",
                      help="the binding of signed frames both ways (default 0)")
    return parser


def _boot_id(text: str) -> int:
    try:
        v = int(text, 0)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if not 0 <= v <= 0xFFFF_FFFF:
        raise argparse.ArgumentTypeError(f"{text} out of range [0, 2**32)")
    return v


def load_key(path: str | None) -> bytes | None:
    """A signing key from a file: 32 raw bytes or 64 hex digits (whitespace ignored)."""
    if path is None:
        return None
    try:
        raw = Path(path).read_bytes()
    except OSError as e:
        raise UsageError(f"{path}: cannot read key: {e.strerror}") from None
    if len(raw) == KEY_SIZE:
        return raw
    text = raw.decode("ascii", "replace").strip()
    try:
        key = bytes.fromhex(text)
    except ValueError:
        key = b""
    if len(key) != KEY_SIZE:
        raise UsageError(f"{path}: key must be {KEY_SIZE} raw bytes or {2 * KEY_SIZE} hex digits")
    return key


def _json_line(d: dict[str, Any]) -> str:
    return json.dumps(d, separators=(", ", ": "))


def cmd_examples() -> int:
    for msg in examples():
        print(_json_line(to_dict(msg)))
    return 0


def cmd_encode(key_file: str | None, boot_id: int = 0) -> int:
    enc = Encoder(load_key(key_file), boot_id=boot_id)
    out = bytearray()
    for lineno, line in enumerate(sys.stdin, 1):
        if not line.strip():
            continue
        try:
            d = json.loads(line)
        except json.JSONDecodeError as e:
            raise UsageError(f"stdin:{lineno}: invalid JSON: {e.msg} at column {e.colno}") from None
        try:
            msg = from_dict(d)
            if isinstance(d, dict) and "seq" in d:
                seq = d["seq"]
                if isinstance(seq, bool) or not isinstance(seq, int) or not 0 <= seq <= 0xFFFF:
                    raise UsageError(f"seq={seq!r} out of range [0, 65535]")
                enc.seq = seq
        except UsageError as e:
            raise UsageError(f"stdin:{lineno}: {e}") from None
        out += enc.encode(msg, now_ms=lineno)
    sys.stdout.buffer.write(out)
    sys.stdout.buffer.flush()
    return 0


def _emit(frames: list[Any]) -> None:
    for f in frames:
        d = to_dict(f.msg)
        d["seq"] = f.seq
        sys.stdout.write(_json_line(d) + "\n")
    if frames:
        sys.stdout.flush()


def _stats_line(dec: StreamDecoder | DatagramDecoder) -> str:
    s = dec.stats.as_dict()
    return _json_line({k: s[k] for k in STATS_KEYS})


def _decode_file(src: BinaryIO, dec: StreamDecoder) -> None:
    while True:
        chunk = src.read1(65536) if hasattr(src, "read1") else src.read(65536)
        if not chunk:
            break
        _emit(dec.feed(chunk, 0))


def cmd_decode(args: argparse.Namespace) -> int:
    key = load_key(args.key_file)
    if args.link is not None:
        if args.file is not None:
            raise UsageError("give either FILE or --link, not both")
        return _decode_link(args, key)
    dec = StreamDecoder(key, max_age_ms=None, boot_id=args.boot_id,
                        follow_hello=bool(args.follow_hello))
    if args.file is None or args.file == "-":
        _decode_file(sys.stdin.buffer, dec)
    else:
        try:
            with open(args.file, "rb") as f:
                _decode_file(f, dec)
        except OSError as e:
            raise UsageError(f"{args.file}: {e.strerror}") from None
    print(_stats_line(dec), file=sys.stderr)
    return 0


def _decode_link(args: argparse.Namespace, key: bytes | None) -> int:
    from protocol.transports import open_transport

    link = open_transport(args.link, role=args.role)
    follow = args.role == "ground" if args.follow_hello is None else bool(args.follow_hello)
    kw: dict[str, Any] = {"boot_id": args.boot_id, "follow_hello": follow}
    dec: StreamDecoder | DatagramDecoder = (DatagramDecoder(key, **kw) if link.datagram
                                            else StreamDecoder(key, **kw))
    t0 = time.monotonic()
    status = 0
    try:
        while True:
            now = time.monotonic()
            if args.duration and now - t0 >= args.duration:
                break
            if args.count and dec.stats.frames >= args.count:
                break
            try:
                data = link.read(0.1)
            except LinkLost as e:
                print(f"link lost: {e}", file=sys.stderr)
                status = 1
                break
            if data:
                _emit(dec.feed(data, int(time.monotonic() * 1000)))
    except KeyboardInterrupt:
        pass
    finally:
        link.close()
    print(_stats_line(dec), file=sys.stderr)
    return status


def serve_echo(link: Any, key: bytes | None = None, count: int = 0,
               stop: Any = None, boot_id: int = 0) -> StreamDecoder | DatagramDecoder:
    """Answer frames on ``link`` until LinkLost, ``count`` answers, or ``stop()`` is true:
    Ping -> Pong (same nonce and t_ms), any other valid message sent back unchanged. Signed
    frames both ways are bound to ``boot_id``. Returns the decoder (its stats)."""
    from protocol.messages import Ping, Pong

    dec: StreamDecoder | DatagramDecoder = (DatagramDecoder(key, boot_id=boot_id)
                                            if link.datagram
                                            else StreamDecoder(key, boot_id=boot_id))
    enc = Encoder(key, timestamp_base_ms=int(time.time() * 1000), boot_id=boot_id)
    answered = 0
    while not (count and answered >= count) and not (stop is not None and stop()):
        try:
            data = link.read(0.05)
        except LinkLost:
            break
        if not data:
            continue
        now = int(time.monotonic() * 1000)
        for f in dec.feed(data, now):
            msg = f.msg
            reply = Pong(msg.nonce, msg.t_ms) if isinstance(msg, Ping) else msg
            out = enc.encode_datagram(reply, now) if link.datagram else enc.encode(reply, now)
            try:
                link.write(out)
            except LinkLost:
                return dec
            answered += 1
    return dec


def cmd_echo(args: argparse.Namespace) -> int:
    from protocol.transports import open_transport

    key = load_key(args.key_file)
    link = open_transport(args.link, role=args.role)
    ready: dict[str, Any] = {"ready": True, "url": args.link}
    if hasattr(link, "slave_path"):
        ready["slave_path"] = link.slave_path
    if hasattr(link, "address"):
        ready["address"] = list(link.address)
    print(json.dumps(ready), flush=True)
    try:
        dec = serve_echo(link, key, args.count, boot_id=args.boot_id)
    except KeyboardInterrupt:
        return 0
    finally:
        link.close()
    print(_stats_line(dec), file=sys.stderr)
    return 0


def cmd_router(args: argparse.Namespace) -> int:
    import signal
    import threading

    from protocol.transports.zenoh_router import ZenohRouter

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    router = ZenohRouter([e for e in args.listen.split(",") if e])
    print(json.dumps({"ready": True, "listen": router.listen}), flush=True)
    try:
        stop.wait()
    except KeyboardInterrupt:
        pass
    finally:
        router.close()
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        if args.command == "examples":
            return cmd_examples()
        if args.command == "encode":
            return cmd_encode(args.key_file, args.boot_id)
        if args.command == "echo":
            return cmd_echo(args)
        if args.command == "router":
            return cmd_router(args)
        return cmd_decode(args)
    except UsageError as e:
        print(f"python -m protocol {args.command}: {e}", file=sys.stderr)
        return 2
    except Error as e:
        print(f"python -m protocol {args.command}: {e}", file=sys.stderr)
        return 1
    except BrokenPipeError:
        return 1
