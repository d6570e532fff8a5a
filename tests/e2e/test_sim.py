"""``groundstation sim``: a whole mission in lockstep with ``firmware-sim --lockstep`` (its own
process), the frames really encoded and decoded, the camera frames really rendered (raw, through
the shared frame file) and tracked, the ground station given the arena without its source."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
ARENA = ROOT / "arenas" / "paper-like.toml"

pytestmark = [pytest.mark.slow, pytest.mark.timeout(400)]


def test_sim_cli_finds_the_source_and_reports_the_json_fields(tmp_path: Path) -> None:
    out = tmp_path / "result.json"
    log = tmp_path / "sim.mcap"
    exe = Path(sys.executable).parent / "groundstation"
    r = subprocess.run([str(exe), "sim", "--arena", str(ARENA), "--source", "70.21,70.21",
                        "--start", "45,55,0", "--algorithm", "bayes", "--seed", "3",
                        "--json", str(out), "--log", str(log), "--report",
                        str(tmp_path / "report")],
                       capture_output=True, text=True, timeout=380, cwd=ROOT)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    res = json.loads(out.read_text())
    for key in ("estimate", "error_cm", "stops", "samples_used", "travel_cm", "travel_s",
                "collisions", "min_clearance_cm", "success", "wall_s", "measurements",
                "strength_estimate"):
        assert key in res, key
    assert res["success"] is True
    assert res["error_cm"] <= 6.0
    assert res["collisions"] == 0 and res["min_clearance_cm"] > 0
    assert res["stops"] == len(res["measurements"]) >= 1
    e = res["estimate"]
    assert math.hypot(e[0] - 70.21, e[1] - 70.21) == pytest.approx(res["error_cm"])
    assert res["travel_cm"] > 5.0 and res["travel_s"] > 0
    # every frame tracked, to a fraction of a millimetre of the emulator's truth
    te = res["tracking_error_cm"]
    assert te["n"] == res["camera"]["frames"] > 100 and res["tracker_lost_frames"] == 0
    assert te["median"] < 0.03 and te["max"] < 0.1
    assert "stop 1 at" in r.stdout
    # the figures and a log that replay can read
    assert (tmp_path / "report" / "mission.png").stat().st_size > 10_000
    rp = subprocess.run([str(exe), "replay", str(log), "--out", str(tmp_path / "replay"),
                         "--json"], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert rp.returncode == 0, rp.stderr[-2000:]
    rep = json.loads(rp.stdout)
    assert rep["stops"] == res["stops"] and rep["frames"] > 100
    assert (tmp_path / "replay" / "mission.png").exists()


def test_the_emulated_cars_calibration_is_accurate_where_missions_read(tmp_path: Path) -> None:
    """The cal.toml that ``sim``, ``demo`` and the e2e tests make for the emulated car (through
    ``calibrate strip/fit`` on the car's radioed readings): inverted at the emulator's true
    mean ADC it returns the true gray within 0.3 gray levels RMS over grays 100-175 (where
    mission readings near the source lie; one gray level is ~8 % of u on a log floor). With
    60 readings per patch the knots' noise gave 0.63 RMS (1.2 max) and a strength estimate
    biased by 20-35 %."""
    import numpy as np

    from calibration import load_calibration
    from firmware_sim.sensor import SensorParams, true_adc
    from groundstation.mission.lockstep import DEFAULT_TESTBED
    from groundstation.sim.emucal import emulator_calibration

    cal = load_calibration(emulator_calibration(tmp_path, DEFAULT_TESTBED, say=lambda s: None))
    g = np.linspace(100.0, 175.0, 301)
    err = cal.gray_from_adc(true_adc(g, SensorParams()))[0] - g
    assert float(np.sqrt(np.mean(err**2))) < 0.3
    assert float(np.abs(err).max()) < 0.8
