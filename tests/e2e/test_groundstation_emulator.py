"""The link manager, camera source, tracker and log against ``firmware-sim`` as its own
process: over Zenoh on 127.0.0.1 (with the emulator killed and started again) and over a real
pty with the camera's MJPEG stream. Checked against the emulator's truth log."""

from __future__ import annotations

import json
import math
import socket
import subprocess
import sys
import time
import uuid
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from firmware_sim.config import write_floor
from groundstation.clock import RealClock
from groundstation.io.link import LinkEvent, LinkManager, LinkSettings, LinkState
from groundstation.io.log import LogWriter, read_log
from groundstation.vision.sources import CameraFrame, open_source
from groundstation.vision.testbed import load_testbed
from groundstation.vision.tracker import TagTracker

ROOT = Path(__file__).resolve().parents[2]
ARENA = ROOT / "arenas" / "paper-like.toml"
BIN = Path(sys.executable).parent


@pytest.fixture(scope="module")
def floor_toml(tmp_path_factory: pytest.TempPathFactory) -> Path:
    n = 700
    yy, xx = np.mgrid[0:n, 0:n]
    r = np.hypot(xx - 0.5 * n, yy - 0.5 * n) / n
    g = np.clip(30 + 200 * np.exp(-r / 0.18), 0, 255).astype(np.uint8)
    return write_floor(tmp_path_factory.mktemp("floor") / "floor.toml", g, (140.0, 140.0),
                       arena="paper-like")


class Emulator:
    """``firmware-sim`` as a process; ``lines`` are its stdout lines up to READY."""

    def __init__(self, args: list[str], stderr: Path) -> None:
        self._err = open(stderr, "w")  # noqa: SIM115
        self.proc = subprocess.Popen([str(BIN / "firmware-sim"), *args],
                                     stdout=subprocess.PIPE, stderr=self._err, text=True)
        self.lines: list[str] = []
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(line.strip())
            if line.strip() == "READY":
                break
        assert self.lines and self.lines[-1] == "READY", (self.lines, stderr.read_text())

    def value(self, key: str) -> str:
        return next(line.split(" ", 1)[1] for line in self.lines if line.startswith(key + " "))

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._err.close()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _until(cond: Callable[[], bool], step: Callable[[], object], timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        step()
        if cond():
            return True
    return False


def _truth(path: Path) -> list[dict[str, object]]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


class Ground:
    """Link + camera + tracker + log, driving the car on a gentle arc when the link is up."""

    def __init__(self, link_url: str, log_path: Path, speed: float = 6.0,
                 key: bytes | None = None) -> None:
        self.speed = speed
        self.clock = RealClock()
        self.log = LogWriter(log_path, self.clock)
        self.events: list[LinkEvent] = []
        log = self.log

        def on_event(ev: LinkEvent) -> None:
            self.events.append(ev)
            log.record_event(ev)

        self.link = LinkManager(link_url, self.clock, LinkSettings(reconnect_s=0.2, key=key),
                                on_frame=log.record_rx, on_tx=log.record_tx,
                                on_event=on_event)
        self.tracker = TagTracker(load_testbed())
        self.camera: object | None = None
        self.poses: list[tuple[CameraFrame, tuple[float, float, float]]] = []
        self.command_id = 0
        self.next_cmd = 0.0

    def step(self) -> None:
        self.link.poll(0.005)
        now = self.clock.monotonic()
        if self.link.healthy and now >= self.next_cmd:
            self.next_cmd = now + 0.1
            self.command_id += 1
            self.link.send(self.link.command(curvature=0.03, speed=self.speed))
        cam = self.camera
        if cam is not None:
            f = cam.read(0.0)  # type: ignore[attr-defined]
            if f is not None:
                res = self.tracker.process(f.image, f.t)
                if res.pose is not None:
                    self.log.log_pose(res.pose, status=res.status)
                    self.poses.append((f, (res.pose.x, res.pose.y, res.pose.theta)))

    def close(self) -> None:
        if self.camera is not None:
            self.camera.close()  # type: ignore[attr-defined]
        self.link.close()
        self.log.close()


def _check_adc_against_truth(log_path: Path, truth: list[dict[str, object]], boot: int) -> int:
    """Every ADC sample the emulator sent in ``boot`` between the first and the last batch the
    ground station received is in the log, exactly once, with the value sent."""
    boots = [r for r in truth if r["type"] == "boot"]
    t_boot = [int(r["t_ms"]) for r in boots]  # type: ignore[call-overload]
    end = t_boot[boot] if boot < len(t_boot) else None
    adc = [r for r in truth if r["type"] == "adc" and int(r["t_ms"]) >= t_boot[boot - 1]  # type: ignore[call-overload]
           and (end is None or int(r["t_ms"]) < end)]  # type: ignore[call-overload]
    got: list[tuple[int, int]] = []
    for rec in read_log(log_path).topic("/link/rx"):
        if rec.data["type"] == "AdcBatch":
            m = rec.data["msg"]
            period = m["period_us"] / 1000.0
            got += [(math.floor(m["t0_ms"] + i * period), s) for i, s in enumerate(m["samples"])]
    lo, hi = min(t for t, _ in got), max(t for t, _ in got)
    sent = [(int(r["car_t_ms"]), int(r["adc"])) for r in adc  # type: ignore[call-overload]
            if lo - 1 <= int(r["car_t_ms"]) <= hi + 1]  # type: ignore[call-overload]
    assert len(sent) > 20
    matched = 0
    j = 0
    for t, v in sent:
        while j < len(got) and got[j][0] < t - 1:
            j += 1
        assert j < len(got) and abs(got[j][0] - t) <= 1 and got[j][1] == v, (t, v, got[j:j + 2])
        matched += 1
        j += 1
    return matched


def _check_poses(poses: list[tuple[CameraFrame, tuple[float, float, float]]],
                 truth: list[dict[str, object]]) -> tuple[float, float, int]:
    """Median position (cm) and heading (deg) errors of tracked frames against the truth log's
    ``frame`` records, matched on the emulator time the camera stamps on each frame."""
    frames = {int(r["t_ms"]): r for r in truth if r["type"] == "frame"}  # type: ignore[call-overload]
    pos, head = [], []
    for f, (x, y, th) in poses:
        assert f.stamp_ms is not None
        r = frames[f.stamp_ms]
        pos.append(math.hypot(x - float(r["x"]), y - float(r["y"])))  # type: ignore[arg-type]
        d = th - math.radians(float(r["theta_deg"]))  # type: ignore[arg-type]
        head.append(abs(math.degrees(math.atan2(math.sin(d), math.cos(d)))))
    return float(np.median(pos)), float(np.median(head)), len(pos)


@pytest.mark.timeout(180)
def test_zenoh_signed_link_camera_and_emulator_restart(tmp_path: Path, floor_toml: Path
                                                       ) -> None:
    """A signed Zenoh link; the emulator process is stopped and a new one started (its
    signing timestamps start again from 0: accepted on the new connection)."""
    port = _free_port()
    prefix = f"gs-e2e-{uuid.uuid4().hex[:8]}"
    link_url = f"zenoh://{prefix}?mode=peer&listen=tcp/127.0.0.1:{port}"
    emu_url = f"zenoh://{prefix}?mode=peer&connect=tcp/127.0.0.1:{port}"
    key = bytes(range(100, 132))
    (tmp_path / "key").write_bytes(key)
    ground = Ground(link_url, tmp_path / "gs.mcap", key=key)   # a signed link
    emus: list[Emulator] = []

    def start(n: int) -> Emulator:
        e = Emulator(["--link", emu_url, "--key", str(tmp_path / "key"),
                      "--arena", str(ARENA), "--floor", str(floor_toml),
                      "--start", "40,30,60", "--camera-fps", "15", "--seed", str(n),
                      "--truth-log", str(tmp_path / f"truth{n}.jsonl")],
                     tmp_path / f"emu{n}.err")
        emus.append(e)
        return e

    try:
        e1 = start(1)
        assert e1.value("CAMERA-ZENOH") == f"{prefix}/camera"
        ground.camera = open_source(f"zenoh://{prefix}/camera?mode=peer&connect=tcp/127.0.0.1:"
                                    f"{port}", ground.clock)
        assert _until(lambda: ground.link.state is LinkState.UP and len(ground.poses) >= 20
                      and ground.link.snapshot().pongs >= 3, ground.step, 60)
        e1.stop()                                   # the emulator goes away ...
        assert _until(lambda: ground.link.state is LinkState.LOST, ground.step, 30)
        n_before = len(ground.poses)
        start(2)                                    # ... and a new one comes up
        assert _until(lambda: ground.link.state is LinkState.UP
                      and len(ground.poses) >= n_before + 10, ground.step, 60)
        emus[1].stop()
        _until(lambda: False, ground.step, 0.3)     # drain what is in flight
    finally:
        ground.close()
        for e in emus:
            e.stop()
    kinds = [e.kind for e in ground.events]
    assert "lost" in kinds and ("peer_restarted" in kinds)
    snap = ground.link.snapshot()
    assert snap.restarts == 1 and snap.rtt_ms_median is not None and snap.rtt_ms_median < 100
    # the log holds every frame the link manager received, raw and decoded
    log = read_log(tmp_path / "gs.mcap")
    assert log.complete
    assert len(log.topic("/link/rx")) == snap.frames
    assert len(log.topic("/link/tx")) == snap.tx_frames
    assert len(log.topic("/pose")) == len(ground.poses)
    assert [r.data["message"].split(":")[0] for r in log.topic("/log")] == [
        f"link {e.kind}" for e in ground.events]
    truth1, truth2 = _truth(tmp_path / "truth1.jsonl"), _truth(tmp_path / "truth2.jsonl")
    assert any(r["type"] == "command" for r in truth1)      # our commands drove the car
    # poses against the truth, frame by frame (the Zenoh attachment is the emulator's time)
    for poses, truth in ((ground.poses[:n_before], truth1), (ground.poses[n_before:], truth2)):
        med_pos, med_head, n = _check_poses(poses, truth)
        print(f"\n[e2e zenoh] poses={n} median position error {10 * med_pos:.3f} mm, heading "
              f"{med_head:.3f} deg")
        assert med_pos <= 0.3 and med_head <= 0.5


@pytest.mark.timeout(180)
def test_pty_link_mjpeg_camera_and_log_against_truth(tmp_path: Path, floor_toml: Path) -> None:
    emu = Emulator(["--link", "pty", "--arena", str(ARENA), "--floor", str(floor_toml),
                    "--start", "40,30,60", "--camera-fps", "15", "--seed", "3",
                    "--truth-log", str(tmp_path / "truth.jsonl")], tmp_path / "emu.err")
    ground: Ground | None = None
    try:
        # the car is told to stand still (the MJPEG stream carries no frame time stamps
        # through cv2, so the poses are compared with the one true pose)
        ground = Ground(emu.value("PTY"), tmp_path / "gs.mcap", speed=0.0)
        ground.camera = open_source(emu.value("CAMERA"), ground.clock)
        g = ground
        assert _until(lambda: g.link.state is LinkState.UP and len(g.poses) >= 30
                      and g.link.snapshot().pongs >= 3, g.step, 60)
        emu.stop()                                  # closes the pty: the serial unplug
        assert _until(lambda: g.link.state is LinkState.LOST, g.step, 30)
    finally:
        if ground is not None:
            ground.close()
        emu.stop()
    assert ground is not None
    kinds = [e.kind for e in ground.events]
    assert "transport_lost" in kinds and kinds.index("up") < kinds.index("transport_lost")
    snap = ground.link.snapshot()
    assert snap.lost == 0 and snap.crc_errors == 0 and snap.malformed == 0
    truth = _truth(tmp_path / "truth.jsonl")
    n = _check_adc_against_truth(tmp_path / "gs.mcap", truth, boot=1)
    log = read_log(tmp_path / "gs.mcap")
    assert len(log.topic("/link/rx")) == snap.frames
    adc_frames = [r for r in log.topic("/link/rx") if r.data["type"] == "AdcBatch"]
    assert sum(len(r.data["msg"]["samples"]) for r in adc_frames) >= n
    frames = [r for r in truth if r["type"] == "frame"]
    assert {(r["x"], r["y"], r["theta_deg"]) for r in frames} == {(40.0, 30.0, 60.0)}
    stamped = [(CameraFrame(f.image, f.t, f.index, f.source, int(frames[0]["t_ms"])), p)  # type: ignore[call-overload]
               for f, p in ground.poses]
    med_pos, med_head, n_poses = _check_poses(stamped, truth)
    assert any(r["type"] == "command" for r in truth)
    print(f"\n[e2e pty] ADC samples matched {n}, poses={n_poses} median position error "
          f"{10 * med_pos:.3f} mm, heading {med_head:.3f} deg")
    assert n_poses >= 15 and med_pos <= 0.3 and med_head <= 0.5
