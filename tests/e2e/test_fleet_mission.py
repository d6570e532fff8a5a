"""A team mission in real time over a Zenoh router (issue 19): a router process, two
``firmware-sim`` processes (car ids 1 and 2, key prefixes ``.../car/1`` and ``.../car/2``,
roof tags 10 and 11, clients of the router, publishing their truth), one ``firmware-sim
camera`` that sees both cars, the ground station's team mission (one link and executive per
car, one tracker following both tags in the one camera, one posterior). Mid-mission the
router is restarted (both links come back), a hand covers car 2's tag (car 2 alone is held
for its stale pose), then car 2's emulator is killed: its car is held, car 1 finishes the
mission and the estimate is right. The mission serves the live view of both cars (the page's
first event has both cars' poses) and writes the team's log (every car's channels under its
id; the view's ``/mission/state`` says car 2 was held by its failsafe, link lost)."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path
from typing import Any

import pytest

from groundstation.io.log import read_log
from groundstation.mission.lockstep import DEFAULT_TESTBED
from groundstation.mission.station import MissionSettings
from groundstation.mission.teamrealtime import run_team_mission
from groundstation.sim.emuproc import EmulatorProcess, free_port
from groundstation.view import ViewOptions
from tests.e2e.harness import ARENA, SOURCE, SPEEDUP, Prepared

pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]


def first_event(url: str) -> list[Any]:
    """The first Server-Sent Event of the live view at ``url``: the newest message of every
    state channel, ``[[topic, log_time_ns, message], ...]``."""
    import urllib.request

    with urllib.request.urlopen(url + "events", timeout=10) as r:
        for line in r:
            if line.startswith(b"data: "):
                return list(json.loads(line[6:]))
    raise AssertionError("no event")

STARTS = [(15.0, 15.0, 45.0), (15.0, 40.0, 45.0)]


def _router(port: int) -> subprocess.Popen[str]:
    p = subprocess.Popen([sys.executable, "-m", "protocol", "router", "--listen",
                          f"tcp/127.0.0.1:{port}"], stdout=subprocess.PIPE, text=True)
    assert p.stdout is not None
    assert json.loads(p.stdout.readline())["ready"]
    return p


def _stop(p: subprocess.Popen[str]) -> None:
    p.terminate()
    try:
        p.wait(10)
    except subprocess.TimeoutExpired:
        p.kill()
        p.wait()


@pytest.fixture(scope="module")
def prep(tmp_path_factory: pytest.TempPathFactory) -> Prepared:
    """The floor, and the emulated car's calibration from the cache ``groundstation sim``
    uses by default (made once by whichever test needs it first)."""
    import tempfile

    from groundstation.mission.lockstep import render_floor
    from groundstation.sim.emucal import emulator_calibration

    floor = render_floor(ARENA, SOURCE, 1.0, tmp_path_factory.mktemp("fleet-prep") / "floor")
    cal = emulator_calibration(Path(tempfile.gettempdir()) / "gs-cache", DEFAULT_TESTBED,
                               say=lambda _s: None)
    return Prepared(floor, cal)


def test_team_mission_over_a_router_survives_a_router_restart_and_a_lost_car(
        prep: Prepared, tmp_path: Path) -> None:
    port = free_port()
    base = f"fleet{os.getpid()}/car"
    router = _router(port)
    emus: list[EmulatorProcess] = []
    lines: list[str] = []
    result: dict[str, Any] = {}
    connect = f"mode=client&connect=tcp/127.0.0.1:{port}"
    tags = [10, 11]
    try:
        for i, (x, y, deg) in enumerate(STARTS):
            car_id = i + 1
            url = f"zenoh://{base}/{car_id}?{connect}"
            emu = EmulatorProcess(url, [
                "--arena", str(ARENA), "--floor", str(prep.floor), "--start", f"{x},{y},{deg}",
                "--seed", str(car_id), "--car-id", str(car_id), "--roof-tag", str(tags[i]),
                "--no-camera", "--truth-log", str(tmp_path / f"truth-{car_id}.jsonl"),
                "--speedup", str(SPEEDUP)])
            emu.start(stderr=open(tmp_path / f"emu-{car_id}.err", "w"))  # noqa: SIM115
            emu.ground_link = url
            emus.append(emu)
        cam = EmulatorProcess(f"zenoh://{base}?{connect}", [
            "--floor", str(prep.floor), "--speedup", str(SPEEDUP)], subcommand=("camera",))
        cam.start(stderr=open(tmp_path / "camera.err", "w"))  # noqa: SIM115
        emus.append(cam)
        assert any(ln == f"CAMERA-ZENOH {base}/camera" for ln in cam.lines), cam.lines
        runner = threading.Thread(target=lambda: result.update(run_team_mission(
            links=[e.ground_link for e in emus[:2]], cameras=[f"zenoh://{base}/camera?{connect}"],
            tags=tags, arena=ARENA, floor=prep.floor, calibration=prep.cal,
            testbed=DEFAULT_TESTBED, settings=MissionSettings(algorithm="bayes", max_time=120.0),
            starts=[(x, y, math.radians(t)) for x, y, t in STARTS], say=lines.append,
            speedup=SPEEDUP, log_path=tmp_path / "team.mcap",
            view=ViewOptions(page=True, port=0, foxglove_port=None, camera_period_s=1.0))),
            daemon=True)
        runner.start()

        def wait_for(cond: Any, timeout: float, what: str) -> None:
            deadline = time.monotonic() + timeout
            while not cond():
                assert runner.is_alive(), "\n".join(lines[-20:])
                assert time.monotonic() < deadline, f"{what}:\n" + "\n".join(lines[-20:])
                time.sleep(0.02)

        # both cars measured at their starts and one is on its way: restart the router
        wait_for(lambda: any("driving" in ln for ln in lines), 120, "no car drove")
        page = first_event(next(ln.split()[1] for ln in lines if ln.startswith("view: ")))
        n_up = [sum(ln.startswith(f"car {i} link up") for ln in lines) for i in (0, 1)]
        _stop(router)
        wait_for(lambda: all(any(ln.startswith(f"car {i} link lost") for ln in lines)
                             for i in (0, 1)), 10, "the links were not lost")
        router = _router(port)
        wait_for(lambda: all(sum(ln.startswith(f"car {i} link up") for ln in lines) > n_up[i]
                             for i in (0, 1)), 30, "the links did not come back")
        # car 2 goes on after the router came back (it may have held for its link and not
        # yet resumed: a tag hidden while it is held anyway would show nothing)
        up2 = max(k for k, ln in enumerate(lines) if ln.startswith("car 1 link up"))
        wait_for(lambda: any(ln.startswith("car 1 [") and any(w in ln for w in (
            "resuming", "driving", "stop ", "next target")) for ln in lines[up2:]), 30,
            "car 2 did not go on after the router came back")
        # a hand over car 2's tag: the camera still sees car 1, car 2 alone is held
        truth = json.loads(urllib.request.urlopen(cam.camera_url.rsplit("/", 1)[0] + "/truth",
                                                  timeout=10).read())
        assert [(c["car"], c["tag"]) for c in truth["cars"]] == [(1, 10), (2, 11)], truth
        n_held = len(lines)
        req = urllib.request.Request(cam.camera_url.rsplit("/", 1)[0] + "/occlude?car=2&s=6",
                                     method="POST")
        assert json.loads(urllib.request.urlopen(req, timeout=10).read())["car"] == 2

        def stale(i: int) -> bool:
            return any(ln.startswith(f"car {i} ") and "holding: stale-pose" in ln
                       for ln in lines[n_held:])
        wait_for(lambda: stale(1), 30, "car 2 was not held when its tag was hidden")
        # car 2's emulator dies: car 1 finishes the mission
        emus[1].kill()
        runner.join(timeout=200)
        assert not runner.is_alive(), "\n".join(lines[-20:])
    finally:
        for e in emus:
            e.stop()
        _stop(router)
        (tmp_path / "mission.txt").write_text("\n".join(lines) + "\n")
    assert result["phase"] == "done", "\n".join(lines[-20:])
    assert result["finished_by"] == 0
    err = math.hypot(result["estimate"][0] - SOURCE[0], result["estimate"][1] - SOURCE[1])
    assert err <= 6.0, (result["estimate"], "\n".join(lines[-20:]))
    lost_car = result["per_car"][1]
    assert "lost" in lost_car["link_events"]
    assert result["per_car"][0]["phase"] == "done"
    # one camera, both tags followed in it; car 1's tag in more frames (car 2's was hidden)
    cam_frames = result["camera"]["frames"]
    seen = [c["camera_frames"] for c in result["per_car"]]
    assert cam_frames > 100 and seen[1] > 50 and seen[0] > seen[1], (cam_frames, seen)
    assert result["camera"]["error"] is None
    # the live view had every car; the log has every car and what held car 2
    assert {"/car1/pose", "/car2/pose", "/scene", "/mission/state"} <= {t for t, _, _ in page}
    c = read_log(tmp_path / "team.mcap")
    assert c.complete
    for car in (1, 2):     # (car 2 may be killed before it drove: samples of car 1 only)
        for kind in ("pose", "link/rx", "link/tx", "mission/stop", "mission/target"):
            assert c.topic(f"/car{car}/{kind}"), (car, kind)
    assert c.topic("/car1/mission/samples")
    states = [r.data["cars"] for r in c.topic("/mission/state")]
    assert all([k["car"] for k in cs] == [1, 2] for cs in states)
    # after the kill: car 2 held by its failsafe (link lost) while car 1 drives on
    assert any(cs[1]["hold_kind"] == "failsafe" and cs[1]["link"]["state"] == "lost"
               and cs[0]["link"]["state"] == "up" for cs in states)
    assert c.topic("/team/summary")[0].data["finished_by"] == 0
    p99 = result["adc_to_command_ms"]["p99"]
    print(f"team mission {result['travel_s']:.1f} s, {result['stops_per_car']} stops, "
          f"error {err:.2f} cm, ADC-to-command p99 {p99:.2f} ms, camera {result['camera']}, "
          f"frames with each tag {seen}")


def test_a_team_of_one_car_ends_done(prep: Prepared, tmp_path: Path) -> None:
    """``demo --cars 1``'s path: a one-car team over the router (its camera the one that
    sees every car, here one) ends ``done`` when its car's decision settles the posterior (it
    once ended ``failed``: the loop stopped with the car before the check for the first done
    car could see it)."""
    port = free_port()
    router = _router(port)
    connect = f"mode=client&connect=tcp/127.0.0.1:{port}"
    url = f"zenoh://solo{os.getpid()}/car/1?{connect}"
    x, y, deg = STARTS[0]
    emu = EmulatorProcess(url, ["--arena", str(ARENA), "--floor", str(prep.floor), "--start",
                                f"{x},{y},{deg}", "--seed", "1", "--car-id", "1",
                                "--no-camera", "--roof-tag", "10", "--speedup", str(SPEEDUP)])
    cam = EmulatorProcess(f"zenoh://solo{os.getpid()}/car?{connect}", [
        "--floor", str(prep.floor), "--speedup", str(SPEEDUP)], subcommand=("camera",))
    lines: list[str] = []
    try:
        with open(tmp_path / "emu.err", "w") as err:
            emu.start(stderr=err)
            cam.start(stderr=err)
            emu.ground_link = url
            result = run_team_mission(
                links=[url], cameras=[f"zenoh://solo{os.getpid()}/car/camera?{connect}"],
                tags=[10], arena=ARENA, floor=prep.floor,
                calibration=prep.cal, testbed=DEFAULT_TESTBED,
                settings=MissionSettings(algorithm="bayes", max_time=120.0),
                starts=[(x, y, math.radians(deg))], say=lines.append, speedup=SPEEDUP)
    finally:
        emu.stop()
        cam.stop()
        _stop(router)
        (tmp_path / "mission.txt").write_text("\n".join(lines) + "\n")
    assert result["per_car"][0]["phase"] == "done", "\n".join(lines[-20:])
    assert result["phase"] == "done" and result["finished_by"] == 0, result["finish_reason"]
    assert result["travel_s"] is not None and result["travel_s"] > 0
    err_cm = math.hypot(result["estimate"][0] - SOURCE[0], result["estimate"][1] - SOURCE[1])
    assert err_cm <= 6.0, result["estimate"]
