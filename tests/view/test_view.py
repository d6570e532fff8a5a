"""The live view's parts on their own: Foxglove schemas and messages, level sets, the
publisher, the hub, the page server (SSE, buttons, slow clients) and the Foxglove server."""

from __future__ import annotations

import base64
import functools
import json
import math
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path
from typing import Any

import jsonschema
import numpy as np
import pytest

from groundstation.clock import RealClock
from groundstation.io import schemas as fx
from groundstation.io.log import LogWriter, read_log
from groundstation.planning.arena import load_arena
from groundstation.planning.discovery.api import Estimate
from groundstation.view import MissionSnapshot, ViewConfig, ViewPublisher
from groundstation.view.hub import CHANNEL_SCHEMAS, LogSink, ViewHub
from groundstation.view.web import WebSink, static_file
from tests.view.fgclient import collect

ROOT = Path(__file__).resolve().parents[2]
ARENA = ROOT / "arenas" / "paper-like.toml"


def gaussian_estimate(cx: float = 70.0, cy: float = 60.0, s: float = 6.0) -> Estimate:
    """A posterior on the 1 cm grid of the 140 x 140 cm floor: (141, 141), sums to 1."""
    y, x = np.mgrid[0:141, 0:141].astype(float)
    f = np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * s * s))
    f /= f.sum()
    return Estimate(position=(cx, cy), strength=1.0, region_area=float("nan"), stops=1,
                    samples_used=10, field=f, field_kind="posterior")


def snapshot(t: float, path: list[Any], est: Any = None, **kw: Any) -> MissionSnapshot:
    args: dict[str, Any] = {"t0": 0.0, "phase": "drive", "hold": "", "paused": False,
                            "error": None, "samples": [], "planned": [], "targets": [],
                            "stops": [], "estimate": est, "link": None}
    args.update(kw)
    return MissionSnapshot(t=t, path=path, **args)


def validator(schema: dict[str, Any]) -> Any:
    jsonschema.Draft7Validator.check_schema(schema)
    return jsonschema.Draft7Validator(schema)


# -- schemas and messages -------------------------------------------------------------------

def test_messages_validate_against_foxglove_schemas() -> None:
    ns = 1_700_000_000_123_456_789
    pose = fx.pose_in_frame(ns, 50.0, 20.0, math.pi / 2)
    validator(fx.POSE_IN_FRAME_SCHEMA).validate(pose)
    assert pose["pose"]["position"] == {"x": 0.5, "y": 0.2, "z": 0.0}     # metres
    assert 2 * math.atan2(pose["pose"]["orientation"]["z"],
                          pose["pose"]["orientation"]["w"]) == pytest.approx(math.pi / 2)
    assert pose["timestamp"] == {"sec": 1_700_000_000, "nsec": 123_456_789}
    arena = load_arena(ARENA)
    ents = [fx.line_entity(ns, f"o{k}", "obstacle", fx.obstacle_outline(o), (0, 0, 0, 1),
                           loop=True) for k, o in enumerate(arena.obstacles)]
    ents.append(fx.spheres_entity(ns, "stops", "stop", [(1.0, 2.0), (3.0, 4.0)], 2.0,
                                  (1, 0, 0, 1)))
    ents.append(fx.footprint_entity(ns, 10, 10, 0.3, 7.0, 3.8, (0, 0, 1, 1)))
    scene = fx.scene_update(ents)
    validator(fx.SCENE_UPDATE_SCHEMA).validate(scene)
    assert len(scene["entities"][3]["lines"][0]["points"]) == 48    # the round post
    with pytest.raises(jsonschema.ValidationError):               # the schema is not vacuous
        validator(fx.SCENE_UPDATE_SCHEMA).validate({"entities": [{"id": 3}]})
    field = gaussian_estimate().field
    assert field is not None
    levels = fx.level_sets(field, "posterior", None)
    grid = fx.grid_message(ns, field, 1.0, levels)
    validator(fx.GRID_SCHEMA).validate(grid)
    validator(fx.COMPRESSED_IMAGE_SCHEMA).validate(fx.compressed_image(ns, b"\xff\xd8jpeg"))
    validator(fx.LOG_SCHEMA).validate(fx.log_message(ns, "phase drive", 2))
    for schema in CHANNEL_SCHEMAS.values():
        jsonschema.Draft7Validator.check_schema(schema)


def test_grid_bytes_decode_to_the_field_and_its_levels() -> None:
    est = gaussian_estimate(80.0, 50.0, 5.0)
    assert est.field is not None
    levels = fx.level_sets(est.field, "posterior", None)
    g = fx.grid_message(0, est.field, 1.0, levels)
    raw = base64.b64decode(g["data"])
    assert len(raw) == g["row_stride"] * 141 and g["column_count"] == 141
    cells = np.frombuffer(raw, dtype=[("value", "<f4"), ("level", "u1")]).reshape(141, 141)
    assert np.allclose(cells["value"], est.field / est.field.max(), atol=1e-6)
    assert np.array_equal(cells["level"], levels)
    i, j = np.unravel_index(np.argmax(cells["value"]), cells.shape)
    assert (j, i) == (80, 50)         # row = y, column = x: node (x = j h, y = i h)
    # cells are centred on the nodes
    assert g["pose"]["position"]["x"] == pytest.approx(-0.005)


def test_level_sets_hold_their_probability_mass() -> None:
    """For a Gaussian the 95 % highest-density region is the disk of radius
    s sqrt(-2 ln 0.05) (= 2.448 s) and the 50 % one of radius s sqrt(2 ln 2) (1.177 s)."""
    s = 8.0
    est = gaussian_estimate(70.0, 70.0, s)
    f = est.field
    assert f is not None
    lev = fx.level_sets(f, "posterior", None)
    assert f[lev >= 1].sum() == pytest.approx(0.95, abs=0.005)
    assert f[lev >= 2].sum() == pytest.approx(0.50, abs=0.005)
    area95 = float((lev >= 1).sum())      # 1 cm^2 cells
    assert area95 == pytest.approx(math.pi * (s * math.sqrt(-2 * math.log(0.05))) ** 2, rel=0.03)
    area50 = float((lev >= 2).sum())
    assert area50 == pytest.approx(math.pi * (s * math.sqrt(2 * math.log(2))) ** 2, rel=0.05)
    # P_M: the sets >= 0.5 max and >= 0.9 max, and the strategy's region
    pm = f / f.max()
    region = pm >= 0.1
    lev_pm = fx.level_sets(pm, "P_M", region)
    assert np.array_equal(lev_pm, (pm >= 0.5).astype(int) + (pm >= 0.9) + region)


# -- publisher and hub ----------------------------------------------------------------------

def test_publisher_keeps_the_newest_state_and_every_event_up_to_its_bound() -> None:
    pub = ViewPublisher(max_events=5)
    for k in range(10):
        pub.publish("mission", k)
        pub.publish("log", ("info", f"line {k}"))
    slots, events = pub.take()
    assert slots == {"mission": 9}
    assert [e[1][1] for e in events] == [f"line {k}" for k in range(5, 10)]   # oldest dropped
    assert pub.take() == ({}, [])
    assert not pub.controllable and pub.stop() is False and pub.resume() is False

    class Ctl:
        paused = False

        def stop(self) -> None:
            self.paused = True

        def resume(self) -> None:
            self.paused = False

    pub.set_controls(Ctl())
    assert pub.stop() and pub.paused
    assert pub.resume() and not pub.paused


def test_publish_is_cheap() -> None:
    pub = ViewPublisher()
    snap = snapshot(1.0, [])
    n = 20000
    t0 = time.perf_counter()
    for _ in range(n):
        pub.publish("mission", snap)
    per_call = (time.perf_counter() - t0) / n
    assert per_call < 20e-6        # ~0.2 us here; a generous bound for a loaded machine


class Collect:
    def __init__(self) -> None:
        self.batches: list[list[Any]] = []

    def send(self, batch: list[Any]) -> None:
        self.batches.append(batch)

    def close(self) -> None:
        pass


def test_hub_turns_a_mission_snapshot_into_foxglove_messages() -> None:
    clock = RealClock()
    pub = ViewPublisher()
    sink = Collect()
    hub = ViewHub(pub, clock, [sink])
    arena = load_arena(ARENA)
    pub.publish("config", ViewConfig(arena=arena, algorithm="bayes", h=1.0,
                                     source=(70.21, 70.21)))
    path = [(0.1 * k, 15.0 + k, 15.0 + k, 0.785) for k in range(20)]
    samples = [(0.1 * k, 15.0 + k, 15.0 + k, 1e-3 * (k + 1), 1e-5, False) for k in range(20)]

    class Stop:
        x, y = 20.0, 20.0

    est = gaussian_estimate()
    planned = [np.array([[34.0, 34.0, 0.0], [40.0, 45.0, 0.5], [50.0, 50.0, 0.5]])]
    pub.publish("mission", snapshot(2.0, path, est, samples=samples, planned=planned,
                                    targets=[(50.0, 50.0)], stops=[Stop()]))
    pub.publish("log", ("warning", "holding: link"))
    out = hub.step()
    topics = [b[0] for b in out]
    assert topics.count("/pose") == 1 and "/scene" in topics and "/posterior" in topics
    assert "/signal" in topics and "/mission/state" in topics and "/log" in topics
    for topic, _, msg, _ in out:
        validator(CHANNEL_SCHEMAS[topic]).validate(msg)
    msg = {b[0]: b[2] for b in out}
    pos = msg["/pose"]["pose"]["position"]
    assert (pos["x"], pos["y"]) == (pytest.approx(0.34), pytest.approx(0.34))
    roles = {e["metadata"][0]["value"] for e in msg["/scene"]["entities"]}
    assert {"floor", "obstacle", "driven", "planned", "target", "stop", "estimate", "car",
            "source"} <= roles
    driven = next(e for e in msg["/scene"]["entities"] if e["id"] == "driven")
    assert len(driven["lines"][0]["points"]) == 20         # 1.4 cm apart: all kept
    assert msg["/signal"]["u"] == [s[3] for s in samples]
    assert msg["/log"]["level"] == 3
    assert sink.batches == [out]
    # the same estimate again: no new grid; nothing new in the path: no new pose
    pub.publish("mission", snapshot(2.1, path, est))
    again = [b[0] for b in hub.step()]
    assert "/posterior" not in again and "/pose" not in again and "/mission/state" in again


class _Stop:
    def __init__(self, x: float, y: float) -> None:
        self.x, self.y = x, y


def team_snapshots(t: float, t0: float = 0.0) -> Any:
    """A team of two ``t`` s into its mission (begun at ``t0`` s on the clock): car 1 drives
    along y = 20 (two stops, a target), car 2 along y = 100 and is held by its failsafe
    (link lost) after 1 s; one shared estimate."""
    from groundstation.view import TeamSnapshot

    k = int(t * 10)
    cars = []
    for cid, y in ((1, 20.0), (2, 100.0)):
        path = [(t0 + 0.1 * j, 15.0 + j, y, 0.0) for j in range(k + 1)]
        samples = [(t0 + 0.1 * j, 15.0 + j, y, 1e-3 * cid * (j + 1), 1e-5, False)
                   for j in range(k + 1)]
        held = cid == 2 and t >= 1.0
        link = {"state": "lost" if held else "up", "rtt_ms_last": 2.0, "rtt_ms_median": 2.0,
                "loss": 0.0, "since_rx_s": 0.1, "frames": 10 * k, "lost": 0, "tx_frames": k}

        class Link:
            pass

        ln = Link()
        ln.__dict__.update(link)
        cars.append(snapshot(t0 + t, path, None, t0=t0, samples=samples,
                             stops=[_Stop(15.0, y)] + ([_Stop(30.0, y)] if t >= 1.5 else []),
                             targets=[(60.0, y + 10)], hold="link" if held else "",
                             planned=[np.array([[15.0 + k, y, 0.0], [60.0, y + 10, 0.5]])],
                             link=ln))
    return TeamSnapshot(t=t0 + t, phase="running", cars=tuple(cars), ids=(1, 2),
                        estimate=_shared_estimate())


@functools.cache
def _shared_estimate() -> Estimate:
    """One estimate object for the whole team mission (a new one means a new grid)."""
    return gaussian_estimate()


def test_hub_draws_every_car_of_a_team() -> None:
    from groundstation.view.hub import CAR_COLORS, hold_kind

    pub = ViewPublisher()
    sink = Collect()
    hub = ViewHub(pub, RealClock(), [sink])
    pub.publish("config", ViewConfig(arena=load_arena(ARENA)))
    pub.publish("team", team_snapshots(1.6))
    out = hub.step()
    topics = [b[0] for b in out]
    assert topics.count("/car1/pose") == 1 and topics.count("/car2/pose") == 1
    assert "/pose" not in topics
    assert topics.count("/scene") == 1 and topics.count("/posterior") == 1   # shared: once
    msg: dict[str, Any] = {}
    for topic, _, m, _ in out:
        validator(CHANNEL_SCHEMAS["/pose" if topic.endswith("/pose") else topic]).validate(m)
        msg.setdefault(topic, m)
    assert msg["/car2/pose"]["pose"]["position"]["y"] == pytest.approx(1.0)    # metres
    sig = [m for t, _, m, _ in out if t == "/signal"]
    assert [m["car"] for m in sig] == [1, 2] and len(sig[1]["u"]) == 17
    ents = {e["id"]: e for e in msg["/scene"]["entities"]}
    for cid in (1, 2):
        for name in ("driven", "planned", "targets", "stops", "car"):
            e = ents[f"car{cid}/{name}"]
            assert {"key": "car", "value": str(cid)} in e["metadata"]
        c = ents[f"car{cid}/driven"]["lines"][0]["color"]
        assert (c["r"], c["g"], c["b"]) == pytest.approx(CAR_COLORS[cid - 1][:3])
        assert len(ents[f"car{cid}/stops"]["spheres"]) == 2
    assert [k for k in ents if "estimate" in k] == ["estimate"]
    st = msg["/mission/state"]
    assert st["stops"] == 4 and st["phase"] == "running"
    assert [(c["car"], c["hold_kind"], c["link"]["state"]) for c in st["cars"]] == [
        (1, "", "up"), (2, "failsafe", "lost")]
    assert st["estimate"]["x"] == pytest.approx(70.0)
    assert [hold_kind(h) for h in ("separation: car 1 in the way", "link", "stale-pose",
                                   "operator", "blocked", "")] == [
        "separation", "failsafe", "failsafe", "operator", "blocked", ""]
    # a new page gets every car's newest pose first
    web = WebSink(0)
    try:
        web.send(out)
        ev = _Events(web.url + "events")
        assert ev.first.wait(10)
        first = {t for t, _, _ in ev.items[0]}
        assert {"/car1/pose", "/car2/pose", "/scene", "/mission/state"} <= first
    finally:
        web.close(linger_s=0.0)


def test_team_stop_is_applied_by_the_control_loop_to_every_car_on_its_mission() -> None:
    """The page's Stop for a team only sets what is wanted (the page server's thread); the
    loop's next look applies it to each car still on its mission, once."""
    from groundstation.view.team import TeamControls

    class Car:        # the two members of an executive the controls use
        def __init__(self, finished: bool) -> None:
            self.finished = finished
            self.calls: list[tuple[float, bool]] = []

        def set_paused(self, now: float, paused: bool) -> None:
            self.calls.append((now, paused))

    cars = [Car(False), Car(True), Car(False)]
    pub = ViewPublisher()
    ctl = TeamControls()
    pub.set_controls(ctl)
    assert pub.stop() and pub.paused
    assert all(c.calls == [] for c in cars)            # nothing touched from this thread
    ctl.apply(1.0, cars)
    ctl.apply(1.1, cars)
    assert pub.resume() and not pub.paused
    ctl.apply(2.0, cars)
    assert [c.calls for c in cars] == [[(1.0, True), (2.0, False)], [],
                                       [(1.0, True), (2.0, False)]]


def write_team_log(path: Path) -> Path:
    """A team log as ``sim --cars 2 --log`` writes one (each car's poses on
    ``/car<id>/pose`` by its :class:`~groundstation.io.log.CarLog`, the view's channels by the
    team's hub through :class:`~groundstation.view.hub.LogSink`), of :func:`team_snapshots`
    over 2 s."""
    from groundstation.geometry import Pose
    from groundstation.io.log import CarLog
    from groundstation.view.team import TeamLogView

    clock = RealClock()
    log = LogWriter(path, clock, background_flush=False)
    view = TeamLogView(log, clock, ViewConfig(arena=load_arena(ARENA), source=(70.21, 70.21)))
    cars = {cid: CarLog(log, cid) for cid in (1, 2)}
    t0 = clock.monotonic()
    for k in range(21):
        snap = team_snapshots(0.1 * k, t0)
        for cid, s in zip(snap.ids, snap.cars, strict=True):
            t, x, y, th = s.path[-1]
            cars[cid].log_pose(Pose(x=x, y=y, theta=th, t=t))
        view.publisher.publish("team", snap)
        view.hub.step()
    view.close()
    log.close()
    return path


def test_a_team_log_has_every_car_for_the_replay_view(tmp_path: Path) -> None:
    from groundstation.view.replay import log_messages

    msgs = log_messages(write_team_log(tmp_path / "team.mcap"))
    topics = [m[0] for m in msgs]
    assert topics.count("/car1/pose") == 21 and topics.count("/car2/pose") == 21
    assert "/pose" not in topics and topics.count("/posterior") == 1
    states = [m[2] for m in msgs if m[0] == "/mission/state"]
    assert states and all(len(st["cars"]) == 2 for st in states)
    assert states[-1]["cars"][1]["hold_kind"] == "failsafe"
    assert [m[1] for m in msgs] == sorted(m[1] for m in msgs)


def test_hub_draws_the_camera_overlay() -> None:
    import cv2

    pub = ViewPublisher()
    hub = ViewHub(pub, RealClock(), [])
    img = np.full((720, 1280, 3), 128, np.uint8)

    class Res:
        status = "lost"
        roi = (100, 100, 300, 260)
        pose = None

    pub.publish("camera", (img, Res()))
    out = hub.step()
    assert [b[0] for b in out] == ["/camera"]
    jpeg = base64.b64decode(out[0][2]["data"])
    small = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    assert small is not None
    assert small.shape == (360, 640, 3)              # scaled to 640 px wide
    # the region of interest is drawn (its top edge at y = 50 after the scale of 1/2)
    assert np.abs(small[50, 60:140].astype(int) - 128).max() > 40
    assert np.abs(small[300, 300:400].astype(int) - 128).max() < 12   # elsewhere untouched


def test_log_sink_writes_the_view_channels_with_their_schemas(tmp_path: Path) -> None:
    clock = RealClock()
    log = LogWriter(tmp_path / "v.mcap", clock, background_flush=False)
    pub = ViewPublisher()
    hub = ViewHub(pub, clock, [LogSink(log)])
    pub.publish("config", ViewConfig(arena=load_arena(ARENA)))
    path = [(0.0, 30.0, 30.0, 0.0)]
    pub.publish("mission", snapshot(1.0, path, gaussian_estimate()))
    hub.step()
    pub.publish("mission", snapshot(1.05, [*path, (1.0, 31.0, 30.0, 0.0)]))
    hub.step()        # within 0.5 s and nothing changed: the scene is not logged again
    log.close()
    c = read_log(tmp_path / "v.mcap")
    schemas = {r.topic: r.schema for r in c.records}
    assert schemas["/scene"] == "foxglove.SceneUpdate"
    assert schemas["/posterior"] == "foxglove.Grid"
    assert schemas["/mission/state"] == "groundstation.MissionState"
    assert len(c.topic("/scene")) == 1 and len(c.topic("/posterior")) == 1
    assert not c.topic("/pose")                 # the mission logs its poses itself
    for r in c.records:
        if r.topic in CHANNEL_SCHEMAS:
            validator(CHANNEL_SCHEMAS[r.topic]).validate(r.data)


# -- the page server ------------------------------------------------------------------------

def _get(url: str) -> tuple[int, bytes]:
    try:
        with urllib.request.urlopen(url, timeout=10) as r:
            return r.status, r.read()
    except urllib.error.HTTPError as e:
        return e.code, e.read()


def _post(url: str) -> int:
    req = urllib.request.Request(url, data=b"", method="POST")
    try:
        with urllib.request.urlopen(req, timeout=10) as r:
            return int(r.status)
    except urllib.error.HTTPError as e:
        return int(e.code)


def test_static_page_is_package_data_and_loads_nothing_from_outside() -> None:
    html = static_file("index.html").decode()
    js = static_file("view.js").decode()
    css = static_file("view.css").decode()
    assert 'src="view.js"' in html and 'href="view.css"' in html
    for text in (html, js, css):
        assert "http://" not in text and "https://" not in text and "//cdn" not in text


class _Events:
    """An SSE reader in a thread: the parsed ``data:`` lists and named events."""

    def __init__(self, url: str) -> None:
        self.items: list[Any] = []
        self.named: list[str] = []
        self.first = threading.Event()
        self._r = urllib.request.urlopen(url, timeout=10)
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        event = ""
        for line in self._r:
            s = line.decode().rstrip("\n")
            if s.startswith("event: "):
                event = s[7:]
            elif s.startswith("data: "):
                if event:
                    self.named.append(event)
                    if event == "end":
                        return
                else:
                    self.items.append(json.loads(s[6:]))
                    self.first.set()
                event = ""


def test_page_server_streams_batches_and_drives_the_buttons() -> None:
    calls: list[str] = []

    def on_stop() -> bool:
        calls.append("stop")
        return True

    def on_resume() -> bool:
        calls.append("resume")
        return True

    web = WebSink(0, on_stop=on_stop, on_resume=on_resume, foxglove_url="ws://x")
    try:
        assert web.url.startswith("http://127.0.0.1:")
        code, body = _get(web.url)
        assert code == 200 and b"<canvas id=\"floor\"" in body
        assert _get(web.url + "view.js")[0] == 200
        assert _get(web.url + "nothing.txt")[0] == 404
        assert json.loads(_get(web.url + "api/config")[1]) == {
            "mode": "live", "foxglove": "ws://x", "controls": True}
        web.send([("/mission/state", 5, {"phase": "drive"}, True)])
        ev = _Events(web.url + "events")
        assert ev.first.wait(10)
        assert ev.items[0] == [["/mission/state", 5, {"phase": "drive"}]]   # the state first
        for k in range(3):
            web.send([("/log", 10 + k, {"message": f"m{k}"}, True)])
        assert _post(web.url + "api/stop") == 200 and _post(web.url + "api/resume") == 200
        assert calls == ["stop", "resume"]
        assert _post(web.url + "api/launch") == 404
        t_end = time.monotonic() + 10
        while len(ev.items) < 4 and time.monotonic() < t_end:
            time.sleep(0.01)
        assert [it[0][2]["message"] for it in ev.items[1:4]] == ["m0", "m1", "m2"]
    finally:
        web.close()
    ev.thread.join(5)
    assert ev.named == ["end"]          # the page is told the stream ended


def test_a_slow_page_loses_batches_then_gets_the_whole_state_again() -> None:
    web = WebSink(0, client_queue=4)
    try:
        r = urllib.request.urlopen(web.url + "events", timeout=10)   # not read yet: slow
        t_end = time.monotonic() + 10
        while web.clients < 1 and time.monotonic() < t_end:
            time.sleep(0.01)
        big = "x" * 200_000            # fills the socket buffers, then the queue
        for k in range(40):
            web.send([("/scene", k, {"k": k, "pad": big}, True)])
        assert web._clients[0].dropped > 0
        done = threading.Event()

        def hub() -> None:          # the hub's next batches (it sends one every 0.1 s)
            while not done.wait(0.05):
                web.send([("/mission/state", 99, {"phase": "dwell"}, True)])

        th = threading.Thread(target=hub, daemon=True)
        th.start()
        scenes: list[int] = []
        state = False
        for line in r:                  # now read what it was given
            if line.startswith(b"data: "):
                for topic, _, msg in json.loads(line[6:]):
                    if topic == "/scene":
                        scenes.append(msg["k"])
                    state = state or topic == "/mission/state"
            if state:
                break
        done.set()
        th.join()
        r.close()
        assert len(scenes) < 40                 # batches were lost ...
        assert scenes[-1] == 39 and state       # ... but the newest state arrived whole
    finally:
        web.close(linger_s=0.0)


def test_replay_server_refuses_the_buttons() -> None:
    web = WebSink(0, mode="replay", log_messages=[["/log", 1, {"message": "x"}]])
    try:
        assert _post(web.url + "api/stop") == 409
        assert json.loads(_get(web.url + "api/log")[1]) == [["/log", 1, {"message": "x"}]]
        assert json.loads(_get(web.url + "api/config")[1])["mode"] == "replay"
    finally:
        web.close()


# -- the Foxglove server --------------------------------------------------------------------

def test_foxglove_client_receives_pose_scene_and_grid_that_validate() -> None:
    from groundstation.view.foxglove_ws import FoxgloveSink

    clock = RealClock()
    fg = FoxgloveSink(0)
    pub = ViewPublisher()
    hub = ViewHub(pub, clock, [fg], period_s=0.05).start()
    stop = threading.Event()
    pub.publish("config", ViewConfig(arena=load_arena(ARENA)))

    def feed() -> None:     # a mission that keeps moving, with a new estimate now and then
        k = 0
        path: list[Any] = []
        while not stop.wait(0.05):
            k += 1
            path.append((0.05 * k, 20.0 + 0.1 * k, 20.0, 0.0))
            est = gaussian_estimate(60.0 + (k // 20), 60.0) if k % 20 == 1 else None
            pub.publish("mission", snapshot(0.05 * k, path, est))

    th = threading.Thread(target=feed, daemon=True)
    th.start()
    try:
        channels, got = collect(fg.url, {"/pose", "/scene", "/posterior"}, timeout_s=60)
    finally:
        stop.set()
        th.join()
        hub.close()
    assert {"/pose", "/scene", "/posterior", "/camera", "/log"} <= set(channels)
    for topic, name in (("/pose", "foxglove.PoseInFrame"), ("/scene", "foxglove.SceneUpdate"),
                        ("/posterior", "foxglove.Grid"), ("/camera", "foxglove.CompressedImage"),
                        ("/log", "foxglove.Log")):
        ch = channels[topic]
        assert ch["schemaName"] == name and ch["encoding"] == "json"
        assert json.loads(ch["schema"]) == CHANNEL_SCHEMAS[topic]
    seen = {t for t, _, _ in got}
    assert {"/pose", "/scene", "/posterior"} <= seen
    for topic, _, msg in got:
        validator(json.loads(channels[topic]["schema"])).validate(msg)


def test_bad_view_port_is_one_line_and_exit_2(tmp_path: Path) -> None:
    import subprocess
    import sys

    exe = Path(sys.executable).parent / "groundstation"
    r = subprocess.run([str(exe), "demo", "--out", str(tmp_path / "o"), "--view", "70000"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert r.stderr.strip() == ("groundstation demo: error: --view 70000: a TCP port is "
                                "0..65535")
    assert not (tmp_path / "o").exists()        # nothing started, nothing written
    r = subprocess.run([str(exe), "replay", str(tmp_path / "none.mcap"), "--view"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "file not found" in r.stderr and r.stderr.count("\n") == 1
