"""``groundstation sim --cars 2``: a team mission in lockstep (one ``firmware-sim --lockstep``
per car, each car's frames rendered and tracked), one posterior, the team's MCAP log with
every car's channels under its id."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from groundstation.io.log import read_log

ROOT = Path(__file__).resolve().parents[2]
ARENA = ROOT / "arenas" / "paper-like.toml"
SOURCE = (70.21, 70.21)

pytestmark = [pytest.mark.slow, pytest.mark.timeout(400)]


def test_sim_two_cars_share_one_posterior_and_log_every_car(tmp_path: Path) -> None:
    out = tmp_path / "team.json"
    log = tmp_path / "team.mcap"
    exe = Path(sys.executable).parent / "groundstation"
    r = subprocess.run([str(exe), "sim", "--arena", str(ARENA), "--source",
                        f"{SOURCE[0]},{SOURCE[1]}", "--start", "45,55,0", "--cars", "2",
                        "--json", str(out), "--log", str(log)],
                       capture_output=True, text=True, timeout=380, cwd=ROOT)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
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
