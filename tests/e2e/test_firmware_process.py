"""``firmware-sim`` as a process: a real pty, real Zenoh on 127.0.0.1, a real TCP socket,
the MJPEG camera opened by cv2.VideoCapture, the lockstep exchange on stdin/stdout, and the
one-line errors on bad input."""

from __future__ import annotations

import contextlib
import json
import os
import queue
import socket
import subprocess
import sys
import tempfile
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from firmware_sim.lockstep import LockstepClient
from protocol.codec import DatagramDecoder, Encoder, StreamDecoder
from protocol.messages import AdcBatch, Command, Hello, Mode, Status
from protocol.transports import Transport, open_transport
from tests.firmware_sim.conftest import ARENA

SIM = str(Path(sys.executable).parent / "firmware-sim")


@contextmanager
def sim(*args: str, timeout: float = 30.0) -> Iterator[tuple[subprocess.Popen[str], dict[str, str]]]:
    """Start firmware-sim, read its announcement lines up to READY (a reader thread, since
    select() on a buffered pipe misses lines already in Python's buffer)."""
    err = tempfile.TemporaryFile(mode="w+")  # noqa: SIM115 (closed below; not a pipe)
    proc = subprocess.Popen([SIM, *args], stdout=subprocess.PIPE, stderr=err, text=True)
    lines: dict[str, str] = {}
    q: queue.Queue[str] = queue.Queue()

    def reader() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            q.put(line)
        q.put("")

    threading.Thread(target=reader, daemon=True).start()
    try:
        deadline = time.monotonic() + timeout
        while True:
            try:
                line = q.get(timeout=max(0.01, deadline - time.monotonic()))
            except queue.Empty:
                raise AssertionError(f"no READY from firmware-sim within {timeout} s") from None
            if not line:
                proc.wait(10)
                err.seek(0)
                raise AssertionError(f"firmware-sim exited: {err.read()}")
            word, _, rest = line.strip().partition(" ")
            lines[word] = rest
            if word == "READY":
                break
        yield proc, lines
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        err.close()


def _measure(tr: Transport, dec: StreamDecoder | DatagramDecoder, enc: Encoder, seconds: float,
             datagram: bool) -> tuple[list[float], list[tuple[float, int]], list[Status]]:
    """Drive forward with fresh commands every 0.2 s; collect sample car times and arrivals.
    What was queued before the start (frames sent before we listened) is drained first, so
    that arrival times are when frames arrive, not when this loop first looks."""
    drain_until = time.monotonic() + 2.0
    while tr.read(0.0) and time.monotonic() < drain_until:
        pass
    t0 = time.monotonic()
    car_times: list[float] = []
    arrivals: list[tuple[float, int]] = []
    statuses: list[Status] = []
    next_cmd = 0.0
    cid = 1
    while True:
        now = time.monotonic() - t0
        if now >= seconds:
            break
        if now >= next_cmd:
            msg = Command(0x5E55_1D01, cid, 0.0, 6.0)
            tr.write(enc.encode_datagram(msg, int(now * 1000)) if datagram
                     else enc.encode(msg, int(now * 1000)))
            cid += 1
            next_cmd += 0.2
        data = tr.read(0.02)
        if not data:
            continue
        t_arr = time.monotonic() - t0
        for fr in dec.feed(data, int(t_arr * 1000)):
            if isinstance(fr.msg, AdcBatch):
                b = fr.msg
                car_times.extend(b.t0_ms + i * b.period_us / 1000 for i in range(len(b.samples)))
                arrivals.append((t_arr, len(b.samples)))
            elif isinstance(fr.msg, Status):
                statuses.append(fr.msg)
    return car_times, arrivals, statuses


def _rates(car_times: list[float], arrivals: list[tuple[float, int]]) -> tuple[float, float]:
    """Sample rate in car time stamps, and on arrival: the least-squares slope of samples
    received so far against arrival time over the whole window (one late batch at an edge
    of the window cannot swing it)."""
    car = (len(car_times) - 1) / ((car_times[-1] - car_times[0]) / 1000)
    t = np.array([a for a, _ in arrivals])
    n = np.cumsum([k for _, k in arrivals])
    assert t[-1] - t[0] > 9.0, "less than 9 s of arrivals"
    arr = float(np.polyfit(t, n, 1)[0])
    return car, arr


def _truth(cam_url: str) -> dict[str, Any]:
    with urllib.request.urlopen(cam_url.replace("stream.mjpg", "truth"), timeout=10) as r:
        return dict(json.load(r))


def test_pty_process_adc_rate_commands_camera(floor_toml: Path, tmp_path: Path) -> None:
    truth_log = tmp_path / "truth.jsonl"
    with sim("--link", "pty", "--arena", str(ARENA), "--floor", str(floor_toml),
             "--start", "70,20,90", "--seed", "4", "--truth-log", str(truth_log),
             "--camera-fps", "10") as (_proc, lines):
        assert lines["PTY"].startswith("/dev/")
        cam = lines["CAMERA"]
        assert cam.startswith("http://127.0.0.1:") and cam.endswith("/stream.mjpg")
        assert cam == lines["HTTP"] + "/stream.mjpg"
        start = _truth(cam)
        tr = open_transport(lines["PTY"])
        try:
            car_times, arrivals, statuses = _measure(tr, StreamDecoder(), Encoder(), 10.0,
                                                     datagram=False)
        finally:
            tr.close()
        car_rate, arr_rate = _rates(car_times, arrivals)
        print(f"pty: ADC {car_rate:.3f} Hz in car time, {arr_rate:.3f} Hz on arrival")
        assert abs(car_rate - 30.0) <= 0.5 and abs(arr_rate - 30.0) <= 0.5
        assert statuses and statuses[-1].mode == Mode.DRIVING
        moved = _truth(cam)
        assert float(moved["y"]) - float(start["y"]) > 30.0      # ~6 cm/s for ~10 s
        # the camera stream opens in OpenCV and shows the markers
        cap = cv2.VideoCapture(cam)
        try:
            ok, img = cap.read()
        finally:
            cap.release()
        assert ok and img.shape[:2] == (720, 1280)
        det = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50))
        _c, ids, _r = det.detectMarkers(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY))
        assert ids is not None and {0, 1, 2, 3, 10} <= set(ids.ravel().tolist())
        # the user's hand
        req = urllib.request.Request(cam.replace("stream.mjpg", "place?x=30&y=80&theta_deg=-45"),
                                     method="POST")
        with urllib.request.urlopen(req, timeout=10) as r:
            placed = json.load(r)
        assert placed["x"] == 30.0 and placed["y"] == 80.0
        assert abs(placed["theta_deg"] + 45.0) < 1e-9
        # into the L-shaped obstacle: refused, nothing changes
        req = urllib.request.Request(cam.replace("stream.mjpg", "place?x=29&y=50&theta_deg=0"),
                                     method="POST")
        try:
            urllib.request.urlopen(req, timeout=10)
            raise AssertionError("placing the car into an obstacle was accepted")
        except urllib.error.HTTPError as e:
            assert e.code == 400 and b"obstacle[0]" in e.read()
        assert _truth(cam)["y"] != 50.0
    recs = [json.loads(line) for line in truth_log.read_text().splitlines()]
    kinds = {r["type"] for r in recs}
    assert {"start", "boot", "adc", "command", "mode", "frame", "place", "end"} <= kinds
    assert len([r for r in recs if r["type"] == "adc"]) >= 290


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_zenoh_process_adc_rate_commands_and_camera(floor_toml: Path) -> None:
    import zenoh
    port = _free_port()
    prefix = f"fstest{os.getpid()}"
    with sim("--link", f"zenoh://{prefix}?mode=peer&listen=tcp/127.0.0.1:{port}",
             "--arena", str(ARENA), "--floor", str(floor_toml), "--start", "70,20,90",
             "--camera-fps", "5") as (_proc, lines):
        assert lines["ZENOH"] == prefix and lines["CAMERA-ZENOH"] == f"{prefix}/camera"
        tr = open_transport(f"zenoh://{prefix}?mode=peer&connect=tcp/127.0.0.1:{port}",
                            role="ground")
        conf = zenoh.Config()
        conf.insert_json5("mode", '"peer"')
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
        session = zenoh.open(conf)
        jpegs: list[tuple[bytes, bytes]] = []
        sub = session.declare_subscriber(
            f"{prefix}/camera",
            lambda s: jpegs.append((s.payload.to_bytes(),
                                    s.attachment.to_bytes() if s.attachment else b"")))
        try:
            assert tr.wait_peer(10.0)
            start = _truth(lines["CAMERA"])
            car_times, arrivals, statuses = _measure(tr, DatagramDecoder(), Encoder(), 10.0,
                                                     datagram=True)
            moved = _truth(lines["CAMERA"])
        finally:
            sub.undeclare()
            session.close()
            tr.close()
        car_rate, arr_rate = _rates(car_times, arrivals)
        print(f"zenoh: ADC {car_rate:.3f} Hz in car time, {arr_rate:.3f} Hz on arrival")
        assert abs(car_rate - 30.0) <= 0.5 and abs(arr_rate - 30.0) <= 0.5
        assert statuses and statuses[-1].mode == Mode.DRIVING
        assert float(moved["y"]) - float(start["y"]) > 30.0
        assert jpegs, "no camera sample on Zenoh"
        img = cv2.imdecode(np.frombuffer(jpegs[-1][0], np.uint8), cv2.IMREAD_GRAYSCALE)
        assert img is not None and img.shape == (720, 1280)
        assert jpegs[-1][1].startswith(b"t_ms=")


def test_speedup_scales_time(floor_toml: Path) -> None:
    with sim("--link", "socket://127.0.0.1:0", "--arena", str(ARENA), "--floor",
             str(floor_toml), "--start", "70,20,90", "--speedup", "4", "--no-camera") \
            as (_proc, lines):
        assert "CAMERA" not in lines
        http = lines["HTTP"]
        try:
            urllib.request.urlopen(http + "/stream.mjpg", timeout=10)
            raise AssertionError("a stream without a camera")
        except urllib.error.HTTPError as e:
            assert e.code == 404
        host, port = lines["SOCKET"].split(":")
        tr = open_transport(f"socket://{host}:{port}")
        dec = StreamDecoder()
        pts: list[tuple[float, float]] = []      # (arrival wall s, car ms of the batch)
        hello = False
        t0 = time.monotonic()
        try:
            while time.monotonic() - t0 < 3.5:
                data = tr.read(0.05)
                now = time.monotonic()
                for fr in dec.feed(data, 0):
                    if isinstance(fr.msg, Hello):
                        hello = True
                    if isinstance(fr.msg, AdcBatch):
                        pts.append((now, fr.msg.t0_ms))
        finally:
            tr.close()
        with urllib.request.urlopen(http + "/truth", timeout=10) as r:
            truth = json.load(r)
        assert truth["t_ms"] > 10_000 and truth["mode"] == "IDLE"
    assert hello                       # repeated until contact, so a late client sees one
    assert len(pts) > 50 and pts[-1][0] - pts[0][0] > 2.5
    ratio = float(np.polyfit([p[0] for p in pts], [p[1] / 1000 for p in pts], 1)[0])
    print(f"speedup 4: car time / wall time = {ratio:.2f}")
    assert abs(ratio - 4.0) < 0.4


def test_lockstep_exchange(floor_toml: Path) -> None:
    def run() -> tuple[bytes, dict[str, object], bytes]:
        proc = subprocess.Popen([SIM, "--lockstep", "--arena", str(ARENA), "--floor",
                                 str(floor_toml), "--start", "70,20,90", "--seed", "5"],
                                stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE)
        assert proc.stdin is not None and proc.stdout is not None
        try:
            client = LockstepClient(proc.stdout, proc.stdin)
            assert client.version == 1 and client.info["camera"] == [1280, 720]
            enc, dec = Encoder(), StreamDecoder()
            radio = b""
            cid = 1
            for _ in range(30):                          # 3 s of driving
                t, got, jpg, tr = client.step(100, enc.encode(Command(0x5E55_1D01, cid, 0.03, 10.0), 0))
                cid += 1
                radio += got
                assert jpg == b"" and tr is None
            t, got, jpg, truth = client.step(100, frame=True, truth=True)
            assert t == 3100 and truth is not None
            frames = dec.feed(radio + got, 0)
            n = sum(len(f.msg.samples) for f in frames if isinstance(f.msg, AdcBatch))
            assert 90 <= n <= 93
            assert truth["mode"] == "DRIVING" and float(truth["y"]) > 35.0
            img = cv2.imdecode(np.frombuffer(jpg, np.uint8), cv2.IMREAD_GRAYSCALE)
            assert img is not None and img.shape == (720, 1280)
            _, _, raw, _ = client.step(0, frame=True, raw=True)     # the same frame, raw
            assert len(raw) == 720 * 1280
            d = np.abs(np.frombuffer(raw, np.uint8).reshape(720, 1280).astype(np.int16) - img)
            assert float(d.mean()) < 2.5
            assert client.place(30.0, 30.0, 0.0) == 3100
            _, _, _, tr2 = client.step(0, truth=True)
            assert tr2 is not None and tr2["x"] == 30.0
            bye = client.quit()
            assert bye["t_ms"] == 3100
            return radio, truth, jpg
        finally:
            proc.stdin.close()
            proc.wait(10)
            assert proc.returncode == 0, proc.stderr.read() if proc.stderr else ""

    a = run()
    b = run()
    assert a[0] == b[0] and a[1] == b[1]            # deterministic for a seed


def test_bad_input_one_line_exit_2(floor_toml: Path, tmp_path: Path) -> None:
    bad_faults = tmp_path / "f.toml"
    bad_faults.write_text("[link]\nloss = 1.5\n")
    cases = [
        (["--floor", str(tmp_path / "missing.toml")], "missing.toml"),
        (["--start", "30,50,0"], "obstacle[0]"),
        (["--start", "30,50"], "--start"),
        (["--faults", str(bad_faults)], "link.loss"),
        (["--loss", "2"], "--loss"),
        (["--link", "zenoh://"], "zenoh"),
    ]
    for extra, needle in cases:
        args = {"--link": "pty", "--arena": str(ARENA), "--floor": str(floor_toml),
                "--start": "70,20,90"}
        for k, v in zip(extra[::2], extra[1::2], strict=True):
            args[k] = v
        argv = [SIM, "--no-camera"] + [x for kv in args.items() for x in kv]
        proc = subprocess.run(argv, capture_output=True, text=True, timeout=60)
        assert proc.returncode == 2, (extra, proc.stderr)
        err = proc.stderr.strip().splitlines()
        assert len(err) == 1 and needle in err[0], (extra, proc.stderr)
        assert proc.stdout == ""


def test_an_emulator_does_not_outlive_its_killed_starter(floor_toml: Path, tmp_path: Path
                                                         ) -> None:
    """``EmulatorProcess`` (demo, tests) starts ``firmware-sim --exit-with-parent``: when the
    starter is SIGKILLed (no cleanup runs), the emulator notices it was re-parented, stops
    the car and closes its truth log with an end record, and exits."""
    truth_log = tmp_path / "truth.jsonl"
    starter = subprocess.Popen(
        [sys.executable, "-c",
         "import sys, threading\n"
         "from groundstation.sim.emuproc import EmulatorProcess\n"
         f"e = EmulatorProcess('pty', ['--arena', {str(ARENA)!r}, '--floor', "
         f"{str(floor_toml)!r}, '--start', '70,20,90', '--no-camera', '--truth-log', "
         f"{str(truth_log)!r}]).start()\n"
         "print(e.proc.pid, flush=True)\n"
         "threading.Event().wait()\n"],
        stdout=subprocess.PIPE, text=True, cwd=Path(__file__).resolve().parents[2])
    try:
        assert starter.stdout is not None
        pid = int(starter.stdout.readline())
        os.kill(pid, 0)                             # the emulator runs
        starter.kill()
        starter.wait(10)
        deadline = time.monotonic() + 60
        while True:
            try:
                os.kill(pid, 0)
            except ProcessLookupError:
                break
            # a zombie until init reaps it counts as gone: its /proc state is Z
            with contextlib.suppress(FileNotFoundError):
                if Path(f"/proc/{pid}/stat").read_text().split(") ", 1)[1][0] == "Z":
                    break
            assert time.monotonic() < deadline, "firmware-sim outlived its starter by 60 s"
            time.sleep(0.05)
    finally:
        if starter.poll() is None:
            starter.kill()
    records = [json.loads(ln) for ln in truth_log.read_text().splitlines()]
    assert records[-1]["type"] == "end" and records[-1]["drive"] == [0.0, 0.0]
