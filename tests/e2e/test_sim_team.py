"""``groundstation sim --cars 2``: a team mission in lockstep (one ``firmware-sim --lockstep``
per car, each car's frames rendered and tracked), one posterior, the team's MCAP log with
every car's channels under its id and the view's channels of every car, read by the standard
``mcap`` reader; ``groundstation replay`` of that log (the shared posterior re-run, a summary
per car, every car's track in ``team.png``) and its messages for ``replay --view``."""

from __future__ import annotations

import contextlib
import io
import json
import math
from pathlib import Path

import pytest

from groundstation.io.log import read_log

ROOT = Path(__file__).resolve().parents[2]
ARENA = ROOT / "arenas" / "paper-like.toml"
SOURCE = (70.21, 70.21)

pytestmark = [pytest.mark.slow, pytest.mark.timeout(400)]


def test_sim_two_cars_share_one_posterior_and_log_every_car(tmp_path: Path) -> None:
    from groundstation.cli import main

    out = tmp_path / "team.json"
    log = tmp_path / "team.mcap"
    # in this process (its main), so that the replay below finds the planner's kernels loaded
    said = io.StringIO()
    with contextlib.redirect_stdout(said), contextlib.redirect_stderr(said):
        rc = main(["sim", "--arena", str(ARENA), "--source", f"{SOURCE[0]},{SOURCE[1]}",
                   "--start", "45,55,0", "--cars", "2", "--json", str(out), "--log", str(log)])
    assert rc == 0, said.getvalue()[-3000:]
    res = json.loads(out.read_text())
    assert res["cars"] == 2 and res["phase"] == "done" and res["success"] is True
    e = res["estimate"]
    assert math.hypot(e[0] - SOURCE[0], e[1] - SOURCE[1]) == pytest.approx(res["error_cm"])
    assert res["error_cm"] <= 6.0
    # both cars measured; the team's stops are the cars' stops
    assert all(k >= 1 for k in res["stops_per_car"]) and sum(res["stops_per_car"]) == res["stops"]
    assert res["collisions"] == 0 and res["car_contacts"] == 0
    assert res["min_separation_cm"] >= 15.0 and res["min_clearance_cm"] > 0
    assert [p["phase"] for p in res["per_car"]] == ["done", "done"]
    got = read_log(log)
    assert got.complete
    for car in (1, 2):
        assert got.topic(f"/car{car}/tracker/pose"), car
        assert got.topic(f"/car{car}/link/rx"), car
        stops = got.topic(f"/car{car}/mission/stop")
        assert len(stops) == res["stops_per_car"][car - 1]
    (summary,) = got.topic("/team/summary")
    assert summary.data["stops"] == res["stops"]
    check_log_and_replay(log, res, tmp_path)


def check_log_and_replay(log: Path, res: dict, tmp_path: Path) -> None:
    """The team log read by the standard ``mcap`` reader (every message JSON with its schema);
    each car's samples, stops, commands and poses and the team's view channels in it; the
    replay of it; its messages for the replay page."""
    from mcap.reader import make_reader

    from groundstation.mission.replay import replay
    from groundstation.view.replay import log_messages

    counts: dict[str, int] = {}
    last: dict[str, dict] = {}
    with open(log, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            assert schema is not None and schema.encoding == "jsonschema"
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            last[channel.topic] = json.loads(message.data)
    for car in (1, 2):
        for kind in ("pose", "tracker/pose", "link/rx", "link/tx", "mission/samples",
                     "mission/target"):
            assert counts.get(f"/car{car}/{kind}", 0) >= 1, (car, kind)
        assert counts.get(f"/car{car}/mission/stop", 0) == res["stops_per_car"][car - 1]
    assert "/pose" not in counts and "/link/rx" not in counts     # every car under its id
    for topic in ("/scene", "/posterior", "/mission/state", "/signal"):
        assert counts.get(topic, 0) >= 1, topic
    state = last["/mission/state"]
    assert [c["car"] for c in state["cars"]] == [1, 2] and state["phase"] == "done"
    assert state["stops"] == res["stops"]
    ents = {e["id"] for e in last["/scene"]["entities"]}
    assert {"car1/driven", "car2/driven", "car1/car", "car2/car", "estimate"} <= ents
    assert last["/team/summary"]["min_separation_cm"] == res["min_separation_cm"]
    # the replay: the shared posterior fed every car's samples and stops again
    rep = replay(log, say=lambda _s: None, team_figure=tmp_path / "team.png")
    assert rep["cars"] == 2 and rep["stops_per_car"] == res["stops_per_car"]
    assert [c["decisions"] for c in rep["per_car"]] == [
        c["logged_decisions"] for c in rep["per_car"]]
    assert math.hypot(rep["estimate"][0] - res["estimate"][0],
                      rep["estimate"][1] - res["estimate"][1]) <= 1.0
    assert rep["error_cm"] <= 6.0
    for c, p in zip(rep["per_car"], res["per_car"], strict=True):
        assert c["samples"] > 0 and c["poses"] > 0
        assert c["travel_cm"] == pytest.approx(p["travel_cm"], abs=5.0)   # tracked vs true
    import cv2

    fig = cv2.imread(str(tmp_path / "team.png"))
    assert fig is not None and fig.shape[0] > 500
    msgs = log_messages(log)
    topics = {m[0] for m in msgs}
    assert {"/car1/pose", "/car2/pose", "/scene", "/mission/state"} <= topics
