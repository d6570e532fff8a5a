"""``python -m protocol``: examples, encode | decode round trip, errors, live link decode."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from protocol.codec import Encoder
from protocol.messages import BY_NAME, Ping, examples, to_dict
from protocol.transports import open_transport

ROOT = Path(__file__).resolve().parents[2]


def run(args: list[str], stdin: bytes = b"", timeout: float = 60) -> subprocess.CompletedProcess[bytes]:
    return subprocess.run([sys.executable, "-m", "protocol", *args], input=stdin, cwd=ROOT,
                          capture_output=True, timeout=timeout, check=False)


def test_examples_encode_decode_round_trip():
    ex = run(["examples"])
    assert ex.returncode == 0
    lines = ex.stdout.decode().splitlines()
    assert [json.loads(ln)["type"] for ln in lines] == list(BY_NAME)
    assert [json.loads(ln) for ln in lines] == [to_dict(m) for m in examples()]
    enc = run(["encode"], ex.stdout)
    assert enc.returncode == 0 and enc.stdout.startswith(b"\x00") and enc.stdout.endswith(b"\x00")
    dec = run(["decode"], enc.stdout)
    assert dec.returncode == 0
    out = [json.loads(ln) for ln in dec.stdout.decode().splitlines()]
    assert [{k: v for k, v in d.items() if k != "seq"} for d in out] == \
        [json.loads(ln) for ln in lines]
    assert [d["seq"] for d in out] == list(range(len(lines)))
    stats = json.loads(dec.stderr.decode().strip().splitlines()[-1])
    assert stats["frames"] == len(lines) == 7 and stats["bytes"] == len(enc.stdout)
    assert stats["crc_errors"] == stats["malformed"] == stats["lost"] == 0
    # decode | encode is exact, seq included
    assert run(["encode"], dec.stdout).stdout == enc.stdout


def test_decode_file_with_damage_counts_it(tmp_path):
    enc = Encoder()
    frames = [enc.encode(Ping(0xDEADBEEF - i, 0x11111111), 0) for i in range(5)]
    bad = bytearray(frames[2])
    assert 0 not in frames[2][6:-1]  # one COBS block from byte 5 on: byte 7 is payload
    bad[7] ^= 0x40
    path = tmp_path / "capture.bin"
    path.write_bytes(frames[0] + b"\x00noise" + frames[1] + bytes(bad) + frames[4])
    dec = run(["decode", str(path)])
    assert dec.returncode == 0
    assert [json.loads(ln)["nonce"] for ln in dec.stdout.decode().splitlines()] == \
        [0xDEADBEEF, 0xDEADBEEF - 1, 0xDEADBEEF - 4]
    stats = json.loads(dec.stderr.decode().splitlines()[-1])
    assert stats["frames"] == 3 and stats["crc_errors"] == 1 and stats["malformed"] == 1
    assert stats["lost"] == 2


def test_usage_errors_exit_2_with_one_line_and_no_output(tmp_path):
    lines = b'{"type": "Ping", "nonce": 1, "t_ms": 2}\n{"type": "Ping", "nonce": -1, "t_ms": 2}\n'
    r = run(["encode"], lines)
    assert r.returncode == 2 and r.stdout == b""
    err = r.stderr.decode().strip()
    assert len(err.splitlines()) == 1 and "stdin:2" in err and "nonce" in err
    r = run(["encode"], b"{not json\n")
    assert r.returncode == 2 and "stdin:1" in r.stderr.decode()
    r = run(["decode", str(tmp_path / "missing.bin")])
    assert r.returncode == 2 and "missing.bin" in r.stderr.decode()
    (tmp_path / "k").write_text("abcd")
    r = run(["decode", "--key-file", str(tmp_path / "k")], b"")
    assert r.returncode == 2 and "32" in r.stderr.decode()
    r = run(["decode", "--link", "nope://x"])
    assert r.returncode != 0 and len(r.stderr.decode().strip().splitlines()) == 1


def test_signed_encode_decode_with_key_file(tmp_path):
    key = tmp_path / "key"
    key.write_text(bytes(range(32)).hex())
    ex = run(["examples"]).stdout
    enc = run(["encode", "--key-file", str(key), "--boot-id", "0x1234abcd"], ex)
    assert enc.returncode == 0
    ok = run(["decode", "--key-file", str(key), "--boot-id", str(0x1234ABCD)], enc.stdout)
    assert len(ok.stdout.splitlines()) == 7
    # bound to another boot: only the Hello (binding 0) verifies
    other_boot = run(["decode", "--key-file", str(key)], enc.stdout)
    assert [json.loads(ln)["type"] for ln in other_boot.stdout.splitlines()] == ["Hello"]
    assert json.loads(other_boot.stderr.decode().splitlines()[-1])["bad_signature"] == 6
    # following the Hello (its boot_id is 0x1234abcd) rebinds: everything verifies
    follow = run(["decode", "--key-file", str(key), "--follow-hello"], enc.stdout)
    assert len(follow.stdout.splitlines()) == 7
    other = tmp_path / "other"
    other.write_bytes(bytes(32))
    bad = run(["decode", "--key-file", str(other)], enc.stdout)
    assert bad.stdout == b""
    assert json.loads(bad.stderr.decode().splitlines()[-1])["bad_signature"] == 7
    unsigned = run(["decode", "--key-file", str(key)], run(["encode"], ex).stdout)
    assert json.loads(unsigned.stderr.decode().splitlines()[-1])["unsigned"] == 7
    r = run(["encode", "--boot-id", "-1"], ex)
    assert r.returncode == 2 and "boot-id" in r.stderr.decode()


def test_decode_from_a_live_socket_link():
    listener = open_transport("socket://127.0.0.1:0?listen=1", role="car")
    try:
        port = listener.address[1]  # type: ignore[attr-defined]
        proc = subprocess.Popen([sys.executable, "-m", "protocol", "decode", "--link",
                                 f"socket://127.0.0.1:{port}", "--count", "7"], cwd=ROOT,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        assert listener.wait_peer(30.0)
        enc = Encoder()
        listener.write(b"".join(enc.encode(m, 0) for m in examples()))
        out, err = proc.communicate(timeout=30)
        assert proc.returncode == 0, err
        got = [json.loads(ln) for ln in out.decode().splitlines()]
        assert [d["type"] for d in got] == list(BY_NAME)
        assert json.loads(err.decode().splitlines()[-1])["frames"] == 7
    finally:
        listener.close()
