"""Acceptance of the live view: headless Chromium (Debian's ``chromium``, driven by
Playwright) against ``groundstation demo --view``, a Foxglove WebSocket client against the same
demo's server, and ``groundstation replay LOG.mcap --view`` on the log it wrote.

Everything synchronizes on events: the lines the demo prints, the page's state
(``window.viewState``), the emulator's ``/truth`` and its truth log; timeouts only bound the
waits. ``make test`` installs ``chromium`` with apt-get when it is missing.
"""

from __future__ import annotations

import json
import math
import queue
import shutil
import subprocess
import sys
import threading
import time
import urllib.request
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import jsonschema
import pytest

from groundstation.io.log import read_log
from groundstation.view.hub import CHANNEL_SCHEMAS
from tests.view.fgclient import collect

# the module fixture runs a whole demo (~3 min on a quiet 2-core machine; bounded for a busy one)
pytestmark = [pytest.mark.slow, pytest.mark.timeout(1200)]

GS = Path(sys.executable).parent / "groundstation"


def chromium() -> str:
    exe = shutil.which("chromium")
    assert exe, "Debian's chromium is needed (make test installs it: apt-get install chromium)"
    return exe


class Lines:
    """A child process's stdout lines, read by a thread; ``wait(prefix)`` returns the first
    line (from the start) that starts with ``prefix``."""

    def __init__(self, proc: subprocess.Popen[str]) -> None:
        self.proc = proc
        self.lines: list[str] = []
        self._new = threading.Condition()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            with self._new:
                self.lines.append(line.rstrip("\n"))
                self._new.notify_all()
        with self._new:
            self.lines.append("<EOF>")
            self._new.notify_all()

    def wait(self, prefix: str, timeout_s: float = 180.0) -> str:
        t_end = time.monotonic() + timeout_s
        with self._new:
            while True:
                for ln in self.lines:
                    if ln.startswith(prefix):
                        return ln
                if "<EOF>" in self.lines:
                    raise AssertionError(f"no line {prefix!r}; output:\n" + "\n".join(self.lines))
                left = t_end - time.monotonic()
                if left <= 0:
                    raise AssertionError(f"no line {prefix!r} within {timeout_s} s")
                self._new.wait(left)


def truth_now(base: str, poll_s: float = 0.1) -> dict[str, Any]:
    """The emulator's true state (``GET /truth``), asked at most every ``poll_s`` so that
    the waits on it do not take the emulator's CPU."""
    time.sleep(poll_s)
    with urllib.request.urlopen(base + "/truth", timeout=5) as r:
        return dict(json.loads(r.read()))


@dataclass
class DemoRun:
    out: Path
    rc: int
    output: list[str]
    console_errors: list[str]
    shots: list[bytes]
    car_px: list[list[float]]
    posterior_cells: int
    stops_at_posterior: int
    stop_window_ms: tuple[int, int]
    resumed_ms: int
    foxglove: tuple[dict[str, Any], list[Any]]
    page_updates: int = 0
    notes: dict[str, Any] = field(default_factory=dict)


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory: pytest.TempPathFactory) -> Iterator[DemoRun]:
    from playwright.sync_api import sync_playwright

    out = tmp_path_factory.mktemp("live-demo")
    proc = subprocess.Popen(
        [str(GS), "demo", "--out", str(out), "--speedup", "2", "--view", "0", "--foxglove", "0"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1)
    lines = Lines(proc)
    try:
        cam = lines.wait("demo: firmware-sim up:").split("camera ", 1)[1].strip()
        emu_base = cam.rsplit("/", 1)[0]
        view_line = lines.wait("view: http://")
        url = view_line.split()[1]
        fg_url = view_line.split("Foxglove: ", 1)[1].rstrip(")")
        fg_result: queue.Queue[Any] = queue.Queue()
        fg_thread = threading.Thread(target=lambda: fg_result.put(collect(
            fg_url, {"/pose", "/scene", "/posterior"}, per_topic=2, timeout_s=150)),
            daemon=True)
        fg_thread.start()
        errors: list[str] = []
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=chromium(), args=["--no-sandbox"])
            page = browser.new_page(viewport={"width": 1100, "height": 760})
            page.on("console", lambda m: errors.append(f"console: {m.text}")
                    if m.type == "error" else None)
            page.on("pageerror", lambda e: errors.append(f"pageerror: {e}"))
            page.goto(url)
            # 1. the car's marker moves between two screenshots
            page.wait_for_function("() => viewState.carPx !== null", timeout=300_000)

            def steady_shot() -> tuple[list[float], bytes]:
                """A screenshot with the marker where ``carPx`` says: the page redraws while
                it is taken, so it counts only if the marker moved < 4 px meanwhile."""
                t_end = time.monotonic() + 120
                while True:
                    before = page.evaluate("viewState.carPx")
                    shot = page.locator("#floor").screenshot()
                    after = page.evaluate("viewState.carPx")
                    if math.hypot(after[0] - before[0], after[1] - before[1]) < 4:
                        return after, shot
                    assert time.monotonic() < t_end, "the marker never held still for a shot"
            px0, shot0 = steady_shot()
            page.wait_for_function(
                "p => Math.hypot(viewState.carPx[0] - p[0], viewState.carPx[1] - p[1]) > 25",
                arg=px0, timeout=300_000)
            px1, shot1 = steady_shot()
            # 2. the posterior is drawn after the first stop
            page.wait_for_function("() => viewState.stops >= 1 && viewState.posteriorCells > 0",
                                   timeout=300_000)
            cells, stops = page.evaluate("[viewState.posteriorCells, viewState.stops]")
            # 3. Stop while the car drives: wait for the drive phase and a moving car
            page.wait_for_function("() => viewState.phase === 'drive' && !viewState.paused",
                                   timeout=300_000)
            t_end = time.monotonic() + 300
            while True:               # until the emulated car is really moving
                assert time.monotonic() < t_end, "the car never drove"
                assert proc.poll() is None, "the demo ended before the car drove"
                try:
                    if abs(truth_now(emu_base)["v"]) >= 1.0:
                        break
                except OSError:       # the emulator's HTTP server busy: ask again
                    continue
            page.click("#stop")
            page.wait_for_function("() => viewState.paused === true", timeout=30_000)
            # the car comes to rest, then stays there for 2 s of emulator time
            t_end = time.monotonic() + 120
            while abs(truth_now(emu_base)["v"]) > 1e-6:
                assert time.monotonic() < t_end, "the car did not stop"
            rest0 = int(truth_now(emu_base)["t_ms"])
            t_end = time.monotonic() + 120
            while int(truth_now(emu_base)["t_ms"]) < rest0 + 2000:
                assert time.monotonic() < t_end
            rest1 = int(truth_now(emu_base)["t_ms"])
            page.click("#resume")
            page.wait_for_function("() => viewState.paused === false", timeout=30_000)
            resumed = int(truth_now(emu_base)["t_ms"])
            # 4. Resume lets the mission finish
            page.wait_for_function("() => viewState.phase === 'done' || viewState.ended",
                                   timeout=600_000)
            updates = int(page.evaluate("viewState.updates"))
            rc = proc.wait(timeout=300)
            lines.thread.join(10)
            browser.close()
        fg_thread.join(30)
        fg = fg_result.get_nowait()
        yield DemoRun(out, rc, lines.lines, errors, [shot0, shot1], [px0, px1], cells, stops,
                      (rest0, rest1), resumed, fg, updates)
    finally:
        if proc.poll() is None:
            proc.terminate()
            proc.wait(30)


def test_page_has_no_console_errors_and_the_demo_finishes(demo_run: DemoRun) -> None:
    assert demo_run.console_errors == []
    # the demo exits 0 on success (error <= 6 cm), 1 when the estimate is off: the view's
    # test asks that the mission ends (Resume lets it finish), not how well on a busy machine
    assert demo_run.rc in (0, 1), "\n".join(demo_run.output[-30:])
    assert demo_run.output[-2].startswith("demo: estimate")
    summary = json.loads((demo_run.out / "summary.json").read_text())
    # (collision-freedom is the mission tests' business, tests/e2e; a machine at load 45 made
    # the control loop's tail ~100 ms and the emulated car touched an obstacle once)
    assert summary["phase"] == "done"
    assert summary["view"]["hub_errors"] == 0
    assert demo_run.page_updates > 50


def test_car_marker_moves_between_two_screenshots(demo_run: DemoRun) -> None:
    (x0, y0), (x1, y1) = demo_run.car_px
    assert math.hypot(x1 - x0, y1 - y0) > 25
    import cv2
    import numpy as np

    a, b = (cv2.imdecode(np.frombuffer(s, np.uint8), cv2.IMREAD_COLOR) for s in demo_run.shots)
    assert a is not None and b is not None
    # the element's box may sit on a fractional pixel: its screenshots then differ by a row
    # or column of the border (622 or 623 px); the canvas is drawn from the same origin
    assert abs(a.shape[0] - b.shape[0]) <= 1 and abs(a.shape[1] - b.shape[1]) <= 1
    h, w = min(a.shape[0], b.shape[0]), min(a.shape[1], b.shape[1])
    diff = np.abs(a[:h, :w].astype(int) - b[:h, :w].astype(int)).sum(axis=2) > 60
    # the marker left where it was and is drawn where it is now (canvas px = image px)
    def changed_near(x: float, y: float) -> bool:
        return bool(diff[max(0, int(y) - 8):int(y) + 8, max(0, int(x) - 8):int(x) + 8].any())
    assert changed_near(x0, y0) and changed_near(x1, y1)


def test_posterior_appears_after_the_first_stop(demo_run: DemoRun) -> None:
    assert demo_run.stops_at_posterior >= 1
    assert demo_run.posterior_cells > 20


def test_stop_button_holds_the_emulated_car_and_resume_finishes(demo_run: DemoRun) -> None:
    truth = [json.loads(ln) for ln in (demo_run.out / "truth.jsonl").read_text().splitlines()
             if ln.strip()]
    t0, t1 = demo_run.stop_window_ms
    assert t1 - t0 >= 2000
    at_rest = [r for r in truth if r["type"] == "adc" and t0 <= r["t_ms"] <= t1]
    assert len(at_rest) >= 50                      # 30 Hz readings over 2 s
    xs = [r["x"] for r in at_rest]
    ys = [r["y"] for r in at_rest]
    assert max(xs) - min(xs) < 1e-3 and max(ys) - min(ys) < 1e-3
    cmds = [r for r in truth if r["type"] == "command" and t0 <= r["t_ms"] <= t1]
    assert all(c["speed"] == 0.0 for c in cmds)   # latched: nothing drives (none executed)
    modes = [(r["t_ms"], r["mode"]) for r in truth if r["type"] == "mode"]
    assert any(m == "ESTOP" and t <= t1 for t, m in modes)     # the car latched its e-stop
    assert any(m != "ESTOP" and t > t1 for t, m in modes)      # and released it on Resume
    before = [r for r in truth if r["type"] == "adc" and t0 - 3000 <= r["t_ms"] < t0]
    assert max(math.hypot(r["x"] - xs[0], r["y"] - ys[0]) for r in before) > 1.0   # it drove
    after = [r for r in truth if r["type"] == "adc" and r["t_ms"] > demo_run.resumed_ms]
    moved = max(math.hypot(r["x"] - xs[-1], r["y"] - ys[-1]) for r in after)
    assert moved > 5.0                             # it drove again after Resume
    summary = json.loads((demo_run.out / "summary.json").read_text())
    assert summary["phase"] == "done"
    assert "operator" in [h for _, h in summary["holds_detail"]]


def test_foxglove_client_gets_pose_scene_and_grid_of_the_demo(demo_run: DemoRun) -> None:
    channels, got = demo_run.foxglove
    seen = {t for t, _, _ in got}
    assert {"/pose", "/scene", "/posterior"} <= seen
    names = {t: channels[t]["schemaName"] for t in ("/pose", "/scene", "/posterior")}
    assert names == {"/pose": "foxglove.PoseInFrame", "/scene": "foxglove.SceneUpdate",
                     "/posterior": "foxglove.Grid"}
    for topic, _, msg in got:
        schema = json.loads(channels[topic]["schema"])
        jsonschema.Draft7Validator(schema).validate(msg)


def test_mcap_log_uses_the_same_schemas(demo_run: DemoRun) -> None:
    c = read_log(demo_run.out / "mission.mcap")
    assert c.complete
    by_topic: dict[str, str] = {r.topic: r.schema for r in c.records}
    for topic in ("/pose", "/scene", "/posterior", "/camera", "/log", "/mission/state",
                  "/signal"):
        assert by_topic[topic] == CHANNEL_SCHEMAS[topic]["title"]
    for r in c.records:
        if r.topic in ("/scene", "/posterior", "/camera", "/pose"):
            jsonschema.Draft7Validator(CHANNEL_SCHEMAS[r.topic]).validate(r.data)
    # the existing channels are still there for replay
    assert c.topic("/link/rx") and c.topic("/mission/samples") and c.topic("/mission/stop")


def check_team_page(browser: Any, tmp: Path) -> None:
    """A team's log (two cars; ``tests/view/test_view.py``'s) in the replay page, in the
    same browser: both cars drawn in their colours where their poses put them, a row each
    in the cars panel with what holds car 2 (its failsafe: link lost), the shared posterior
    once; earlier on the slider, car 2 is not held yet and fewer stops are made."""
    import cv2
    import numpy as np

    from groundstation.view.replay import log_messages
    from groundstation.view.web import WebSink
    from tests.view.test_view import write_team_log

    web = WebSink(0, mode="replay", log_messages=log_messages(write_team_log(tmp / "t.mcap")))
    try:
        page = browser.new_page(viewport={"width": 1100, "height": 760})
        errors: list[str] = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.goto(web.url)
        page.wait_for_function("() => viewState.rendered > 0 && "
                               "Object.keys(viewState.cars).length === 2", timeout=30_000)
        cars = page.evaluate("viewState.cars")
        rows = page.evaluate("[...document.querySelectorAll('#cars tr[id]')]"
                             ".map(r => [r.id, r.className])")
        shot = cv2.imdecode(np.frombuffer(page.locator("#floor").screenshot(), np.uint8),
                            cv2.IMREAD_COLOR)
        n = page.evaluate("viewState.rendered")
        page.fill("#slider", "300")
        page.wait_for_function("n => viewState.rendered > n", arg=n, timeout=30_000)
        early = page.evaluate("viewState.cars")
        page.close()
    finally:
        web.close(linger_s=0.0)
    assert errors == []
    assert rows == [["car-1", ""], ["car-2", "held failsafe"]]
    assert (cars["1"]["holdKind"], cars["2"]["holdKind"], cars["2"]["link"]) == (
        "", "failsafe", "lost")
    assert cars["1"]["pose"]["y"] == pytest.approx(20.0) and cars["2"]["pose"]["y"] == \
        pytest.approx(100.0)
    # each footprint in its car's colour (BGR): car 1 blue, car 2 orange
    for cid, blue in (("1", True), ("2", False)):
        x, y = (round(v) for v in cars[cid]["px"])
        assert shot is not None
        b, _g, r = (int(v) for v in shot[y, x - 3])
        assert (b > r + 60) if blue else (r > b + 60), (cid, b, r)
    assert early["2"]["holdKind"] == "" and early["1"]["stops"] == 1
    assert early["1"]["pose"]["x"] < cars["1"]["pose"]["x"]


def test_replay_view_plays_the_log_with_a_time_slider(demo_run: DemoRun,
                                                      tmp_path: Path) -> None:
    from playwright.sync_api import sync_playwright

    proc = subprocess.Popen([str(GS), "replay", str(demo_run.out / "mission.mcap"), "--view"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            bufsize=1)
    lines = Lines(proc)
    try:
        url = lines.wait("view: http://", timeout_s=60).split()[1]
        errors: list[str] = []
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=chromium(), args=["--no-sandbox"])
            page = browser.new_page(viewport={"width": 1100, "height": 760})
            page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.goto(url)
            page.wait_for_function("() => viewState.connected && viewState.mode === 'replay'",
                                   timeout=60_000)
            page.wait_for_function("() => viewState.rendered > 0", timeout=30_000)
            end = page.evaluate("[viewState.phase, viewState.carPx, viewState.stops]")
            n = page.evaluate("viewState.rendered")
            page.fill("#slider", "150")          # fires the slider's input event
            page.wait_for_function("n => viewState.rendered > n", arg=n, timeout=30_000)
            early = page.evaluate("[viewState.phase, viewState.carPx, viewState.stops]")
            assert page.is_disabled("#stop")          # a replay cannot move the car
            check_team_page(browser, tmp_path)        # and a team's log: every car
            browser.close()
        assert errors == []
        assert end[0] == "done" and end[2] >= 2
        assert early[2] < end[2]                       # fewer stops earlier in the mission
        assert math.hypot(early[1][0] - end[1][0], early[1][1] - end[1][1]) > 10
    finally:
        proc.terminate()
        proc.wait(30)
    assert proc.returncode == 0
