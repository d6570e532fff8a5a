"""The C receiver sketched in docs/protocol.md, compiled and run: it must find exactly the
frames the Python decoder accepts, on the golden vectors and on a corrupted stream."""

from __future__ import annotations

import random
import re
import shutil
import subprocess
from pathlib import Path

from protocol.channel import Impairment, impair, random_message
from protocol.codec import Encoder, StreamDecoder, cobs_decode
from protocol.messages import SCHEMA_BYTES

DOC = Path(__file__).resolve().parents[2] / "docs" / "protocol.md"

HARNESS_HEAD = """
#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>
#include <stdio.h>
size_t cobs_decode_in_place(uint8_t *p, size_t n);
uint32_t crc32_update(uint32_t crc, const uint8_t *p, size_t n);
static void handle_body(const uint8_t *b, size_t len);
static void count_malformed(void) { puts("M"); }
"""

HARNESS_TAIL = """
static const uint8_t SCHEMA[128] = { %(table)s };
static const bool KNOWN[128] = { %(known)s };
static void handle_body(const uint8_t *b, size_t len) {
    uint8_t t = b[1] & 0x7F;
    if (!KNOWN[t]) { puts("M"); return; }
    uint32_t crc = crc32_update(crc32_update(0, b, len - 4), &SCHEMA[t], 1);
    uint32_t got = (uint32_t)b[len - 4] | (uint32_t)b[len - 3] << 8
                 | (uint32_t)b[len - 2] << 16 | (uint32_t)b[len - 1] << 24;
    if (crc != got) { puts("C"); return; }
    printf("F ");
    for (size_t i = 0; i < len; i++) printf("%%02x", b[i]);
    puts("");
}
int main(void) { int c; while ((c = getchar()) != EOF) on_byte((uint8_t)c); return 0; }
"""


def build(tmp_path: Path) -> Path:
    cc = shutil.which("cc") or shutil.which("gcc")
    assert cc, "a C compiler is needed to check the C reference in docs/protocol.md"
    blocks = re.findall(r"```c\n(.*?)```", DOC.read_text(), re.S)
    assert len(blocks) == 2, "docs/protocol.md: expected the receiver and the CRC blocks"
    table = ", ".join(f"[{t}] = 0x{s:02x}" for t, s in SCHEMA_BYTES.items())
    known = ", ".join(f"[{t}] = true" for t in SCHEMA_BYTES)
    src = HARNESS_HEAD + "\n".join(blocks) + HARNESS_TAIL % {"table": table, "known": known}
    (tmp_path / "rx.c").write_text(src)
    exe = tmp_path / "rx"
    r = subprocess.run([cc, "-std=c99", "-O1", "-Wall", "-Werror", "-o", str(exe),
                        str(tmp_path / "rx.c")], capture_output=True, text=True, check=False)
    assert r.returncode == 0, r.stderr
    return exe


def c_bodies(exe: Path, stream: bytes) -> list[bytes]:
    out = subprocess.run([str(exe)], input=stream, capture_output=True, check=True,
                         timeout=60).stdout.decode()
    return [bytes.fromhex(ln[2:]) for ln in out.splitlines() if ln.startswith("F ")]


def test_c_receiver_matches_python_decoder(tmp_path):
    exe = build(tmp_path)
    rng = random.Random(5)
    enc = Encoder(seq=65000)
    frames = [enc.encode(random_message(rng), 0) for _ in range(3000)]
    # clean stream: every frame
    assert c_bodies(exe, b"".join(frames)) == [cobs_decode(f[1:-1]) for f in frames]
    # corrupted stream: the same frames as the Python decoder (which also checks fields)
    data, intact = impair(frames, Impairment(ber=1e-3, drop=0.005, garbage=0.1, truncate=0.02),
                          rng)
    py = [cobs_decode(f.raw[1:-1]) for f in StreamDecoder().feed(data, 0)]
    c = c_bodies(exe, data)
    assert c == py
    assert len(c) >= sum(intact) > 1000


def test_c_receiver_on_the_golden_vectors(tmp_path):
    from tests.protocol.test_docs import golden_vectors

    vectors = golden_vectors()
    exe = build(tmp_path)
    stream = b"".join(v[3] for v in vectors)
    assert c_bodies(exe, b"\x17garbage" + stream) == [v[2] for v in vectors]
