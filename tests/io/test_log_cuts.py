"""A real mission log cut at every byte: :func:`read_log` never raises, recovers a prefix of
the whole log's records that grows with the cut (every record the stock MCAP reader finds in
the same prefix, and the whole records at the start of a cut chunk), says where it stopped;
``groundstation replay`` on a prefix exits 0 or 2 with one line, never a traceback.

The log is a short (6 s of mission time) lockstep mission against ``firmware-sim --lockstep``
made by the fixture: header, the mission metadata, schemas and channels, then chunks of frames,
poses and mission events with their message indexes, the summary section and the footer.
"""

from __future__ import annotations

import contextlib
import io
import itertools
import json
import struct
from pathlib import Path

import pytest
from mcap.records import Message
from mcap.stream_reader import StreamReader

from groundstation.io.log import LogContents, read_log, repair_log

ROOT = Path(__file__).resolve().parents[2]
ARENA = ROOT / "arenas" / "paper-like.toml"

pytestmark = [pytest.mark.slow, pytest.mark.timeout(600)]


@pytest.fixture(scope="module")
def mission_log(tmp_path_factory: pytest.TempPathFactory) -> bytes:
    from groundstation.mission.lockstep import simulate
    from groundstation.mission.station import MissionSettings

    path = tmp_path_factory.mktemp("cuts") / "mission.mcap"
    res = simulate(arena=ARENA, source=(70.21, 70.21), start=(45.0, 55.0, 0.0),
                   algorithm="bayes", log_path=path, settings=MissionSettings(max_time=6.0),
                   say=lambda s: None)
    assert res["phase"] == "failed"      # the 6 s time limit: a short mission, a real log
    return path.read_bytes()


def _top_level_ends(data: bytes) -> list[int]:
    """Offsets just past each top-level record (a slow walk of opcode + length)."""
    ends, pos = [], 8
    while pos + 9 <= len(data):
        _, length = struct.unpack_from("<BQ", data, pos)
        pos += 9 + length
        if pos > len(data):
            break
        ends.append(pos)
    return ends


def _stock_messages(data: bytes) -> int:
    """Messages the stock MCAP stream reader yields from ``data`` before it fails."""
    n = 0
    with contextlib.suppress(Exception):
        for rec in StreamReader(io.BytesIO(data), validate_crcs=True).records:
            n += isinstance(rec, Message)
    return n


def _key(r: object) -> tuple[str, int, int]:
    return (r.topic, r.sequence, r.log_time_ns)  # type: ignore[attr-defined]


def test_every_cut_recovers_a_growing_prefix(mission_log: bytes, tmp_path: Path) -> None:
    data = mission_log
    whole = read_log_bytes(data, tmp_path)
    assert whole.complete and whole.error is None and whole.bytes_read == len(data)
    keys = [_key(r) for r in whole.records]
    assert len(keys) > 300
    ends = _top_level_ends(data)
    # every byte of the first records (magic, header, the start of the metadata), the last
    # bytes of the metadata and every top-level record's end +-1 (where a record becomes
    # whole), and a stride over the rest
    meta_end = ends[1]
    cuts = set(range(400)) | set(range(meta_end - 64, meta_end + 64))
    cuts |= set(range(0, len(data) + 1, 97))
    cuts |= {c + d for c in ends for d in (-1, 0, 1) if 0 <= c + d <= len(data)}
    cuts.add(len(data))
    prev = 0
    grew = 0
    for cut in sorted(cuts):
        got = read_log_bytes(data[:cut], tmp_path)
        n = len(got.records)
        assert n >= prev, (cut, n, prev)
        grew += n > prev
        prev = n
        assert [_key(r) for r in got.records] == keys[:n], cut
        assert got.size == cut and 0 <= got.bytes_read <= cut
        if cut < len(data):
            assert not got.complete and got.error, cut
            assert "\n" not in got.error
        if cut in ends:      # a clean record boundary: at least what the stock reader finds
            assert n >= _stock_messages(data[:cut]), cut
            assert got.bytes_read == cut
    assert prev == len(keys)
    assert grew >= 10      # once per chunk at least
    print(f"{len(cuts)} cuts of a {len(data)}-byte log: records recovered grew at {grew} of "
          f"them, to {len(keys)}")


def read_log_bytes(data: bytes, tmp_path: Path) -> LogContents:
    p = tmp_path / "cut.mcap"
    p.write_bytes(data)
    return read_log(p)


@pytest.mark.parametrize("compression", ["none"])
def test_a_cut_chunk_gives_the_records_before_the_cut(compression: str, tmp_path: Path) -> None:
    """Cut in the middle of a chunk: the messages whole in its first part are recovered (the
    stock reader loses the whole chunk). A zstd chunk of a mission log is one zstd block
    (< 128 kB), which decodes only whole, so a cut there loses the chunk."""
    from groundstation.clock import VirtualClock
    from groundstation.io.log import LogWriter

    path = tmp_path / "c.mcap"
    with LogWriter(path, VirtualClock(), compression=compression) as w:
        for i in range(200):
            w.write("/estimator", {"i": i, "pad": "x" * 50})
    data = path.read_bytes()
    ends = _top_level_ends(data)
    sizes = [(b - a, a) for a, b in itertools.pairwise(ends)]
    length, start = max(sizes)           # the largest record: the chunk of the 200 messages
    assert data[start] == 0x06
    counts = []
    for frac in (0.3, 0.6, 0.9):
        cut = start + int(frac * length)
        got = read_log_bytes(data[:cut], tmp_path)
        idx = [r.data["i"] for r in got.topic("/estimator")]
        assert idx == list(range(len(idx)))
        assert len(idx) > _stock_messages(data[:cut])
        assert got.bytes_read == start and "Chunk record" in (got.error or "")
        counts.append(len(idx))
    assert counts == sorted(set(counts)) and counts[-1] >= 100, counts


def test_repair_log_makes_an_indexed_log_from_any_cut(mission_log: bytes,
                                                     tmp_path: Path) -> None:
    from mcap.reader import make_reader

    data = mission_log
    for cut in (len(data) // 3, len(data) // 2 + 7, len(data) - 5):
        src = tmp_path / "src.mcap"
        src.write_bytes(data[:cut])
        n = repair_log(src, tmp_path / "fixed.mcap")
        assert n == len(read_log(src).records)
        with open(tmp_path / "fixed.mcap", "rb") as f:
            reader = make_reader(f)
            assert sum(1 for _ in reader.iter_messages()) == n
            assert "groundstation" in {m.name for m in reader.iter_metadata()}


def test_replay_on_cut_logs_exits_0_or_2_with_one_line(mission_log: bytes,
                                                      tmp_path: Path) -> None:
    """``groundstation replay`` in-process (its ``main``) on cuts of every kind: in the magic,
    in the header, in the metadata, in the first chunk, in the data section, in the footer."""
    from groundstation.cli import main

    data = mission_log
    ends = _top_level_ends(data)
    cuts = [0, 5, 8, 20, ends[1] - 3, ends[1], ends[2] + 100, len(data) // 2 + 11,
            len(data) - 3, len(data)]
    codes = {}
    for cut in cuts:
        p = tmp_path / f"cut-{cut}.mcap"
        p.write_bytes(data[:cut])
        err, out = io.StringIO(), io.StringIO()
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
            rc = main(["replay", str(p), "--json", "--out", str(tmp_path / f"r{cut}")])
        codes[cut] = rc
        assert rc in (0, 2), (cut, rc)
        if rc == 2:
            lines = [ln for ln in err.getvalue().splitlines() if ln.strip()]
            assert len(lines) == 1 and str(p) in lines[0], (cut, err.getvalue())
            assert out.getvalue() == ""
        else:
            summary = json.loads(out.getvalue())
            assert summary["log_complete"] == (cut == len(data))
            assert summary["log_bytes_read"] <= cut and summary["log_size"] == cut
    # no metadata before the metadata record is whole; a replay once it is
    assert codes[0] == codes[20] == codes[ends[1] - 3] == 2
    assert codes[ends[1]] == codes[len(data)] == 0
