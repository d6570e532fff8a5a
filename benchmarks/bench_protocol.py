"""Protocol benchmarks: decode throughput, the >= 1M-frame corruption suite, Zenoh round trip.

``python -m benchmarks --only protocol --out /tmp/x.md`` runs this section alone.
"""

from __future__ import annotations

import json
import random
import select
import socket
import statistics
import subprocess
import sys
import time
import uuid
import zlib
from collections.abc import Callable
from pathlib import Path

from protocol.channel import Impairment, impair, random_message, run_channel
from protocol.codec import DatagramDecoder, Encoder, StreamDecoder
from protocol.messages import Message, Mode, Ping, Pong, Status
from protocol.transports import Transport, open_transport

ROOT = Path(__file__).resolve().parents[1]
RUNS = 5


def _median_time(fn: Callable[[], object], runs: int = RUNS) -> tuple[float, float]:
    """(median wall time, median CPU time of this process) of ``runs`` calls, in s. On a
    shared machine the CPU time is the better measure of one core's throughput."""
    wall, cpu = [], []
    for _ in range(runs):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return statistics.median(wall), statistics.median(cpu)


def _status_frames(n: int, rng: random.Random) -> list[Message]:
    """Status messages: 32-byte stream frames (the '~30-byte frame' of the target)."""
    return [Status(Mode(rng.randint(0, 2)), rng.randint(0, 15), rng.randint(3000, 4200),
                   rng.randint(0, 2**32 - 1), rng.randint(0, 1000), rng.randint(0, 2**32 - 1),
                   rng.randint(0, 2**32 - 1), rng.randint(0, 100)) for _ in range(n)]


def _length_prefixed(bodies: list[bytes]) -> bytes:
    return b"".join(bytes([len(b)]) + b for b in bodies)


def _parse_length_prefixed(data: bytes) -> int:
    """Baseline: a plain length-prefixed parse with CRC check, trusting the length byte."""
    i, n, ok = 0, len(data), 0
    crc32 = zlib.crc32
    while i < n:
        ln = data[i]
        body = data[i + 1:i + 1 + ln]
        i += 1 + ln
        if len(body) >= 8 and crc32(body[:-4]) == int.from_bytes(body[-4:], "little"):
            ok += 1
    return ok


def bench_throughput() -> list[str]:
    rng = random.Random(1)
    n = 100_000
    msgs = _status_frames(n, rng)
    enc = Encoder()
    frames = [enc.encode(m, 0) for m in msgs]
    stream = b"".join(frames)
    mean_len = len(stream) / n
    mixed_enc = Encoder()
    mixed = b"".join(mixed_enc.encode(random_message(rng), 0) for _ in range(n))
    mixed_len = len(mixed) / n
    bodies = [f[1:-1] for f in frames]  # same sizes as the COBS frames
    lp = _length_prefixed([b[:-4] + zlib.crc32(b[:-4]).to_bytes(4, "little") for b in bodies])

    def decode(data: bytes, chunk: int) -> None:
        dec = StreamDecoder()
        got = 0
        for i in range(0, len(data), chunk):
            got += len(dec.feed(data[i:i + chunk], 0))
        assert got == n, got

    def crc_only() -> None:
        crc32 = zlib.crc32
        for f in frames:
            crc32(f)

    def encode() -> None:
        e = Encoder()
        for m in msgs:
            e.encode(m, 0)

    key = bytes(range(32))
    senc = Encoder(key)
    signed = b"".join(senc.encode(m, i) for i, m in enumerate(msgs))
    signed_len = len(signed) / n

    def decode_signed() -> None:
        dec = StreamDecoder(key, max_age_ms=None)
        got = 0
        for i in range(0, len(signed), 4096):
            got += len(dec.feed(signed[i:i + 4096], i))
        assert got == n, got

    t_dec = _median_time(lambda: decode(stream, 4096))
    t_signed = _median_time(decode_signed)
    t_dec64 = _median_time(lambda: decode(stream, 64))
    t_mixed = _median_time(lambda: decode(mixed, 4096))
    t_lp = _median_time(lambda: _parse_length_prefixed(lp))
    t_crc = _median_time(crc_only)
    t_enc = _median_time(encode)
    rows = [
        ("StreamDecoder, Status frames, 4096-byte reads", mean_len, t_dec),
        ("StreamDecoder, Status frames, 64-byte reads", mean_len, t_dec64),
        ("StreamDecoder, random mix of all types, 4096-byte reads", mixed_len, t_mixed),
        ("StreamDecoder, signed Status frames (HMAC check), 4096-byte reads", signed_len,
         t_signed),
        ("Encoder.encode, Status frames", mean_len, t_enc),
        ("baseline: length-prefixed parse + CRC (no COBS, no messages)", mean_len, t_lp),
        ("baseline: zlib.crc32 alone per frame", mean_len, t_crc),
    ]
    out = [
        "### Decode throughput (one core)",
        "",
        f"{n} frames per run, median of {RUNS} runs; target >= 100k frames/s.",
        "",
        "Frames per CPU-second of this process (time.process_time: the measure of one core on "
        "a shared machine) and per wall-clock second; the ratio compares CPU times.",
        "",
        "| what | frame bytes | frames / CPU-s | CPU time per frame | frames / wall-s | "
        "ratio to length-prefixed |",
        "|---|---|---|---|---|---|",
    ]
    for what, ln, (wall, cpu) in rows:
        out.append(f"| {what} | {ln:.1f} | {n / cpu:,.0f} | {cpu / n * 1e6:.2f} µs | "
                   f"{n / wall:,.0f} | {cpu / t_lp[1]:.2f} |")
    return out


def _lp_intact_lost(n: int, imp: Impairment, seed: int) -> tuple[int, int]:
    """The design note's counter-example: a length-prefixed stream through the same channel,
    parsed trusting the length byte. Returns (intact frames, intact frames lost)."""
    rng = random.Random(seed)
    enc = Encoder()
    bodies = [enc.encode_datagram(random_message(rng), 0) for _ in range(n)]
    frames = [bytes([len(b)]) + b for b in bodies]
    data, intact = impair(frames, imp, rng)
    got: set[bytes] = set()
    dec = DatagramDecoder()
    i = 0
    while i < len(data):
        ln = data[i]
        body = data[i + 1:i + 1 + ln]
        i += 1 + ln
        if dec.feed(body, 0):
            got.add(body)
    lost = sum(1 for k in range(n) if intact[k] and bodies[k] not in got)
    return sum(intact), lost


def bench_corruption() -> list[str]:
    scenarios = {
        "BER 1e-4": Impairment(ber=1e-4),
        "BER 1e-3": Impairment(ber=1e-3),
        "1 % dropped bytes": Impairment(drop=0.01),
        "20 % garbage bursts": Impairment(garbage=0.20),
        "5 % truncated frames": Impairment(truncate=0.05),
        "all of the above": Impairment(ber=1e-3, drop=0.01, garbage=0.20, truncate=0.05),
    }
    per = 170_000
    out = [
        "### Corruption suite",
        "",
        f"{per:,} random frames per scenario ({per * len(scenarios):,} in all), fed in random "
        "chunks of 1-512 bytes. *Intact* = the frame's bytes and both delimiters arrived "
        "untouched. The last column is the design note's counter-example: the same channel "
        "with a length-prefixed framing whose parser trusts the length byte (20k frames).",
        "",
        "| scenario | frames | intact | decoded | intact lost | corrupted accepted | "
        "rejected (crc / malformed) | time | length-prefixed: intact lost |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    total_lost = total_bad = 0
    for k, (name, imp) in enumerate(scenarios.items()):
        t0 = time.perf_counter()
        o = run_channel(per, imp, seed=1000 + k)
        dt = time.perf_counter() - t0
        total_lost += o.intact_lost
        total_bad += o.corrupted_accepted
        lp_intact, lp_lost = _lp_intact_lost(20_000, imp, seed=2000 + k)
        out.append(f"| {name} | {o.sent:,} | {o.intact:,} | {o.decoded:,} | {o.intact_lost} | "
                   f"{o.corrupted_accepted} | {o.stats['crc_errors']:,} / "
                   f"{o.stats['malformed']:,} | {dt:.1f} s | "
                   f"{lp_lost:,} of {lp_intact:,} ({100 * lp_lost / max(lp_intact, 1):.1f} %) |")
    out += ["", f"Total: {total_lost} intact frames lost, {total_bad} corrupted frames accepted, "
            "0 exceptions."]
    return out


# ------------------------------------------------------------------------ round trips
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _spawn_echo(url: str) -> tuple[subprocess.Popen[str], dict[str, object]]:
    proc = subprocess.Popen([sys.executable, "-m", "protocol", "echo", "--link", url], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    assert proc.stdout is not None
    r, _, _ = select.select([proc.stdout], [], [], 60)
    line = proc.stdout.readline() if r else ""
    if not line:
        proc.kill()
        raise RuntimeError(f"echo peer for {url} did not start")
    return proc, json.loads(line)


def _round_trips(link: Transport, n: int) -> list[float]:
    enc = Encoder()
    dec: StreamDecoder | DatagramDecoder = DatagramDecoder() if link.datagram else StreamDecoder()

    def send(msg: Message) -> None:
        link.write(enc.encode_datagram(msg, 0) if link.datagram else enc.encode(msg, 0))

    # synchronize: ping until the first pong
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        send(Ping(0, 0))
        data = link.read(0.2)
        if data and any(isinstance(f.msg, Pong) for f in dec.feed(data, 0)):
            break
    while link.read(0.1):
        pass
    rtts = []
    for i in range(1, n + 1):
        t0 = time.perf_counter()
        send(Ping(i, 0))
        done = False
        while not done:
            data = link.read(2.0)
            if not data:
                raise RuntimeError("ping lost")
            done = any(f.msg == Pong(i, 0) for f in dec.feed(data, 0))
        rtts.append(time.perf_counter() - t0)
    return rtts


def _pct(xs: list[float], q: float) -> float:
    s = sorted(xs)
    return s[min(len(s) - 1, int(q * len(s)))]


def bench_round_trip() -> list[str]:
    n = 1000
    results: dict[str, tuple[float, float]] = {}
    for kind in ("zenoh", "socket", "pty"):
        p50s, p99s = [], []
        for _ in range(3):
            if kind == "zenoh":
                port = _free_port()
                prefix = f"bench/{uuid.uuid4().hex[:10]}"
                proc, _ = _spawn_echo(f"zenoh://{prefix}?listen=tcp/127.0.0.1:{port}")
                link = open_transport(f"zenoh://{prefix}?connect=tcp/127.0.0.1:{port}")
                link.wait_peer(30)
            elif kind == "socket":
                proc, ready = _spawn_echo("socket://127.0.0.1:0?listen=1")
                addr = ready["address"]
                assert isinstance(addr, list)
                link = open_transport(f"socket://127.0.0.1:{addr[1]}")
            else:
                proc, ready = _spawn_echo("pty://")
                link = open_transport(str(ready["slave_path"]))
            try:
                rtts = _round_trips(link, n)
            finally:
                link.close()
                proc.kill()
                proc.wait()
            p50s.append(_pct(rtts, 0.5))
            p99s.append(_pct(rtts, 0.99))
        results[kind] = (statistics.median(p50s), statistics.median(p99s))
    base = results["socket"][0]
    out = [
        "### Round trip between two processes on 127.0.0.1 (Ping -> Pong)",
        "",
        f"{n} pings per run after synchronization, one at a time; median over 3 runs of each "
        "run's p50 and p99. The peer is `python -m protocol echo`; the times include "
        "encoding and decoding on both sides.",
        "",
        "| transport | p50 | p99 | p50 ratio to socket:// |",
        "|---|---|---|---|",
    ]
    names = {"zenoh": "Zenoh peer-to-peer (tcp, best effort, express)",
             "socket": "socket:// (TCP, pyserial) - baseline", "pty": "pty (pyserial on slave)"}
    for kind, (p50, p99) in results.items():
        out.append(f"| {names[kind]} | {p50 * 1e3:.3f} ms | {p99 * 1e3:.3f} ms | "
                   f"{p50 / base:.2f} |")
    return out


def run() -> str:
    lines = ["## Protocol", ""]
    lines += [*bench_throughput(), ""]
    lines += [*bench_round_trip(), ""]
    lines += bench_corruption()
    return "\n".join(lines)


if __name__ == "__main__":
    print(run())
