"""The C SHA-256 and HMAC-SHA256 (firmware/sha256.c) against Python's hashlib and hmac, under
ASan+UBSan: 10,000 random keys and messages, half of them with lengths at the 64-byte block
boundaries (55/56/57, 63/64/65, 119/120/121, 127/128/129, ...) and keys longer than a block
(which HMAC hashes first)."""

from __future__ import annotations

import hashlib
import hmac
import random
from pathlib import Path

from tests.firmware.conftest import run_driver

BOUNDARY = (0, 1, 31, 32, 33, 55, 56, 57, 63, 64, 65, 111, 112, 119, 120, 121, 127, 128, 129,
            183, 184, 191, 192, 193, 255, 256, 257)


def test_sha256_and_hmac_match_python(fwtest: Path) -> None:
    rng = random.Random(20261217)
    cases: list[tuple[bytes, bytes]] = []
    for i in range(10_000):
        nm = rng.choice(BOUNDARY) if i % 2 else rng.randrange(0, 300)
        nk = rng.choice((0, 1, 16, 32, 63, 64, 65, 100, 128, 129)) if i % 3 else \
            rng.randrange(0, 200)
        cases.append((rng.randbytes(nk), rng.randbytes(nm)))
    lines = "".join(f"{k.hex() or '-'} {m.hex() or '-'}\n" for k, m in cases)
    r = run_driver(fwtest, ["crypto"], lines)
    assert r.returncode == 0, r.stderr
    out = r.stdout.splitlines()
    assert len(out) == len(cases)
    bad = [(k.hex(), m.hex()) for (k, m), line in zip(cases, out, strict=True)
           if line.split() != [hashlib.sha256(m).hexdigest(),
                               hmac.new(k, m, hashlib.sha256).hexdigest()]]
    assert bad == [], f"{len(bad)} mismatches, first {bad[:1]}"
    lengths = {len(m) for _, m in cases}
    assert {55, 56, 63, 64, 65, 119, 120, 127, 128} <= lengths
    assert any(len(k) > 64 for k, _ in cases)
