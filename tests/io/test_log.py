"""MCAP logging: Foxglove-compatible JSON channels, time-based flushing, crash recovery."""

from __future__ import annotations

import base64
import json
import math
import os
import signal
import subprocess
import sys
import textwrap
import time
from dataclasses import dataclass
from pathlib import Path

import pytest
from mcap.reader import make_reader

from groundstation.clock import VirtualClock
from groundstation.io.log import LogWriter, read_log, repair_log, to_jsonable
from protocol.codec import Encoder
from protocol.messages import AdcBatch, Command, Mode, Status


@dataclass(frozen=True)
class _Pose:
    t: float
    x: float
    y: float
    theta: float


def test_channels_round_trip_and_foxglove_schemas(tmp_path: Path) -> None:
    clock = VirtualClock(start=5.0)
    path = tmp_path / "a.mcap"
    enc = Encoder()
    adc = AdcBatch(t0_ms=100, period_us=33_333, samples=(500, 501))
    cmd = Command(session_id=0x5E551D01, command_id=7, curvature=0.05, speed=10.0)
    with LogWriter(path, clock, metadata={"arena": "paper-like"}) as log:
        log.log_pose(_Pose(t=5.0, x=70.0, y=35.0, theta=math.pi / 2), status="roi")
        clock.advance(0.1)
        raw = enc.encode(adc, 100)
        log.log_rx(raw, adc, seq=0)
        log.log_tx(enc.encode(cmd, 110), cmd, seq=1)
        log.log_link_stats({"state": "up", "frames": 3})
        log.log_estimator({"estimate": [70.1, 70.3], "area": 12.5})
        log.log_text("phase: search", level="warning")
        status = Status(mode=Mode.DRIVING, flags=0, battery_mv=7400, frames_rx=1,
                        frames_rejected=0, last_command_id=7, uptime_ms=1000, collisions=0)
        log.log_rx(enc.encode(status, 120), status, seq=2)
    got = read_log(path)
    assert got.complete and got.error is None
    topics = [r.topic for r in got.records]
    assert topics == ["/pose", "/tracker/pose", "/link/rx", "/link/tx", "/link/stats",
                      "/estimator", "/log", "/link/rx"]
    pose = got.topic("/pose")[0]
    assert pose.schema == "foxglove.PoseInFrame"
    d = pose.data
    assert d["frame_id"] == "floor"
    assert d["pose"]["position"] == {"x": 0.7, "y": 0.35, "z": 0.0}
    q = d["pose"]["orientation"]
    assert (q["z"], q["w"]) == pytest.approx((math.sin(math.pi / 4), math.cos(math.pi / 4)))
    assert d["timestamp"]["sec"] * 10**9 + d["timestamp"]["nsec"] == pose.log_time_ns
    assert got.topic("/tracker/pose")[0].data == {"t": 5.0, "x": 70.0, "y": 35.0,
                                                  "theta": math.pi / 2, "status": "roi"}
    rx = got.topic("/link/rx")[0].data
    assert base64.b64decode(rx["raw_b64"]) == raw and rx["len"] == len(raw)
    assert rx["type"] == "AdcBatch" and rx["msg"] == {"t0_ms": 100, "period_us": 33_333,
                                                      "samples": [500, 501]}
    assert got.topic("/link/rx")[1].data["msg"]["mode"] == "DRIVING"
    assert got.topic("/link/tx")[0].data["msg"] == {"session_id": 0x5E551D01, "command_id": 7,
                                                    "curvature": 0.05, "speed": 10.0}
    assert got.topic("/log")[0].data["level"] == 3
    # the stock (indexed, time-ordered) reader opens the complete file too, schemas included
    with open(path, "rb") as f:
        reader = make_reader(f)
        msgs = list(reader.iter_messages())
        assert len(msgs) == 8
        schemas = {s.name: json.loads(s.data) for s, _, _ in msgs if s is not None}
    pif = schemas["foxglove.PoseInFrame"]["properties"]
    assert set(pif) == {"timestamp", "frame_id", "pose"}
    assert set(pif["pose"]["properties"]["orientation"]["properties"]) == {"x", "y", "z", "w"}


def test_flush_interval_bounds_what_a_cut_file_loses(tmp_path: Path) -> None:
    """Cut the file at every byte length seen after a write: the records recovered are always
    a prefix, and every record older than the flush interval is in it."""
    clock = VirtualClock()
    path = tmp_path / "b.mcap"
    log = LogWriter(path, clock, flush_interval_s=0.5)
    sizes = []
    for i in range(60):
        clock.advance(0.05)
        log.write("/estimator", {"i": i, "t": clock.monotonic()})
        sizes.append((i, clock.monotonic(), os.path.getsize(path)))
    data = path.read_bytes()
    for i, t, size in sizes:
        cut = tmp_path / "cut.mcap"
        cut.write_bytes(data[:size])
        got = read_log(cut)
        idx = [r.data["i"] for r in got.topic("/estimator")]
        assert idx == list(range(len(idx)))
        assert (not got.complete and got.error is not None) or size == len(data)
        older = [j for j, tj, _ in sizes if tj <= t - 0.5 - 1e-9]
        assert set(older) <= set(idx), (i, idx[-1:] if idx else None)
    log.close()
    assert len(read_log(path).topic("/estimator")) == 60


def test_stock_reader_gets_nothing_from_a_truncated_log_but_read_log_does(tmp_path: Path
                                                                          ) -> None:
    clock = VirtualClock()
    path = tmp_path / "c.mcap"
    log = LogWriter(path, clock, flush_interval_s=0.5)
    for i in range(40):
        clock.advance(0.05)
        log.write("/estimator", {"i": i})
    truncated = tmp_path / "t.mcap"
    truncated.write_bytes(path.read_bytes())  # as a crash leaves it: no summary, no footer
    log.close()
    with open(truncated, "rb") as f, pytest.raises(Exception):  # noqa: B017
        list(make_reader(f).iter_messages())
    got = read_log(truncated)
    assert not got.complete
    assert [r.data["i"] for r in got.records] == list(range(len(got.records)))
    assert len(got.records) >= 30
    # repaired: a complete file the stock indexed reader opens, same messages and times
    fixed = tmp_path / "fixed.mcap"
    assert repair_log(truncated, fixed) == len(got.records)
    with open(fixed, "rb") as f:
        msgs = list(make_reader(f).iter_messages())
    assert [json.loads(m.data)["i"] for _, _, m in msgs] == [r.data["i"] for r in got.records]
    assert [m.log_time for _, _, m in msgs] == [r.log_time_ns for r in got.records]
    assert {s.name for s, _, _ in msgs if s is not None} == {"groundstation.EstimatorSummary"}


def test_tracker_results_are_logged_frame_by_frame(tmp_path: Path) -> None:
    from groundstation.geometry import Pose
    from groundstation.vision.tracker import TrackResult

    clock = VirtualClock(start=1.0)
    path = tmp_path / "track.mcap"
    with LogWriter(path, clock) as log:
        log.log_track(TrackResult(t=1.0, status="full", pose=Pose(t=1.0, x=10.0, y=20.0, theta=0.5),
                                  homography_updated=True, markers_seen=5))
        log.log_track(TrackResult(t=1.1, status="lost", roi=(1, 2, 30, 40), markers_seen=0))
        log.log_track(TrackResult(t=1.2, status="rejected",
                                  candidate=Pose(t=1.2, x=90.0, y=20.0, theta=0.5), markers_seen=5))
    got = read_log(path)
    frames = [r.data for r in got.topic("/tracker/frame")]
    assert [f["status"] for f in frames] == ["full", "lost", "rejected"]
    assert frames[1]["roi"] == [1, 2, 30, 40] and frames[2]["candidate"]["x"] == 90.0
    assert [r.data["status"] for r in got.topic("/tracker/pose")] == ["full"]
    assert len(got.topic("/pose")) == 1
    assert got.topic("/tracker/frame")[1].log_time_ns - got.topic("/tracker/frame")[0].log_time_ns \
        == 100_000_000


def test_odd_values_still_give_valid_json(tmp_path: Path) -> None:
    clock = VirtualClock()
    path = tmp_path / "odd.mcap"
    with LogWriter(path, clock) as log:
        log.log_pose(_Pose(t=0.0, x=float("nan"), y=1.0, theta=0.0), note=b"\x01")
        log.log_rx(b"\x00\x01", None, seq=None, extra={"k": float("inf")})
    got = read_log(path)
    assert got.complete
    assert got.topic("/tracker/pose")[0].data["x"] is None
    assert got.topic("/tracker/pose")[0].data["note"] == "AQ=="
    rx = got.topic("/link/rx")[0].data
    assert rx["msg"] is None and rx["type"] is None and rx["extra"] == {"k": None}


def test_to_jsonable() -> None:
    import numpy as np

    assert to_jsonable({"a": (1, 2.5, float("nan")), "b": b"\x00\xff", "m": Mode.IDLE,
                        "n": np.float32(1.5), "arr": np.arange(3)}) == {
        "a": [1, 2.5, None], "b": "AP8=", "m": "IDLE", "n": 1.5, "arr": [0, 1, 2]}


CHILD = textwrap.dedent("""
    import os, sys, time
    from groundstation.clock import RealClock
    from groundstation.io.log import LogWriter
    path, truth = sys.argv[1], sys.argv[2]
    clock = RealClock()
    log = LogWriter(path, clock, flush_interval_s=0.5)
    fd = os.open(truth, os.O_WRONLY | os.O_CREAT | os.O_TRUNC)
    start = time.monotonic()
    i = 0
    ready = False
    while True:
        wall = clock.wall_ns()
        log.write("/estimator", {"i": i, "wall_ns": wall})
        os.write(fd, f"{i} {wall}\\n".encode())
        i += 1
        if not ready and time.monotonic() - start > 1.5:
            print("ready", flush=True)
            ready = True
        time.sleep(0.004)
""")


@pytest.mark.timeout(60)
def test_sigkill_leaves_a_log_readable_up_to_one_second_before_the_kill(tmp_path: Path
                                                                       ) -> None:
    path, truth = tmp_path / "crash.mcap", tmp_path / "truth.txt"
    proc = subprocess.Popen([sys.executable, "-c", CHILD, str(path), str(truth)],
                            stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        assert proc.stdout.readline().strip() == "ready"
        # keep it writing a little longer, measured by its own progress, then kill
        n0 = len(truth.read_text().splitlines())
        deadline = time.monotonic() + 20
        while len(truth.read_text().splitlines()) < n0 + 100 and time.monotonic() < deadline:
            time.sleep(0.01)
        kill_ns = time.time_ns()
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.kill()
        proc.wait()
    written = [tuple(map(int, line.split())) for line in truth.read_text().splitlines()
               if len(line.split()) == 2]
    got = read_log(path)
    assert not got.complete
    idx = [r.data["i"] for r in got.topic("/estimator")]
    assert idx == list(range(len(idx))), "recovered records must be a gap-free prefix"
    must = [i for i, wall in written if wall <= kill_ns - 1_000_000_000]
    assert len(must) > 100
    assert set(must) <= set(idx)
    last_wall = got.topic("/estimator")[-1].data["wall_ns"]
    assert (written[-1][1] - last_wall) / 1e9 <= 1.0   # at most 1 s of the child's writing lost


def test_background_writer_keeps_order_and_never_blocks_the_caller(tmp_path: Path) -> None:
    """With ``background_write`` a log call only enqueues: it returns while another thread
    holds the writer's lock (as during a chunk's compression), the records keep the order of
    the calls, ``flush`` makes all of them readable from the open file, ``close`` completes it."""
    import threading

    clock = VirtualClock()
    path = tmp_path / "bg.mcap"
    log = LogWriter(path, clock, background_write=True, writer_nice=5)
    enc = Encoder()
    held, release = threading.Event(), threading.Event()

    def hold_lock() -> None:
        with log._lock:
            held.set()
            release.wait(30)

    holder = threading.Thread(target=hold_lock, daemon=True)
    holder.start()
    assert held.wait(10)
    done = threading.Event()

    def calls() -> None:
        for i in range(200):
            cmd = Command(session_id=1, command_id=i, curvature=0.0, speed=1.0)
            log.log_tx(enc.encode(cmd, i), cmd, t=i * 0.01, seq=i)
            log.log_pose(_Pose(t=i * 0.01, x=float(i), y=2.0, theta=0.1))
        done.set()

    caller = threading.Thread(target=calls, daemon=True)
    caller.start()
    assert done.wait(10), "a log call waited for the writer's lock"
    release.set()
    holder.join(10)
    log.flush()
    got = read_log(path)        # the open file: no summary yet
    assert not got.complete
    assert [r.data["seq"] for r in got.topic("/link/tx")] == list(range(200))
    assert [r.data["x"] for r in got.topic("/tracker/pose")] == [float(i) for i in range(200)]
    log.close()
    done_log = read_log(path)
    assert done_log.complete and len(done_log.topic("/pose")) == 200
    assert log.write_errors == 0
    with pytest.raises(ValueError):
        log.log_text("after close")


def test_a_teams_log_has_every_cars_channels_under_its_id(tmp_path: Path) -> None:
    from groundstation.io.log import CarLog

    clock = VirtualClock()
    path = tmp_path / "team.mcap"
    with LogWriter(path, clock) as base:
        cars = {i: CarLog(base, i) for i in (1, 2)}
        for k in range(3):
            clock.jump_to(float(k + 1))
            for i, log in cars.items():
                log.log_pose(_Pose(float(k), 10.0 * i, 5.0, 0.1))
                log.log_text(f"car {i} step {k}")
        cars[2].register("/mission/stop", {"title": "Stop", "type": "object"})
        cars[2].write("/mission/stop", {"index": 1})
        cars[1].close()          # a car's view does not close the team's log
        base.log_text("team")
    got = read_log(path)
    assert got.complete
    for i in (1, 2):
        poses = got.topic(f"/car{i}/tracker/pose")
        assert [r.data["x"] for r in poses] == [10.0 * i] * 3
        assert len(got.topic(f"/car{i}/log")) == 3
    assert [r.data for r in got.topic("/car2/mission/stop")] == [{"index": 1}]
    assert not got.topic("/car1/mission/stop") and not got.topic("/pose")
    assert len(got.topic("/log")) == 1
