"""Fault profiles: the example files load, bad fields are named, occlusion hides the tag."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from firmware_sim.config import ConfigError, load_arena, load_floor, load_testbed
from firmware_sim.faults import FaultProfile, load_faults
from firmware_sim.sensor import Window
from firmware_sim.world import World, WorldSettings

ROOT = Path(__file__).resolve().parents[2]


def test_example_profiles_load() -> None:
    files = sorted((ROOT / "config").glob("faults-*.toml"))
    assert len(files) >= 3
    chaos = load_faults(ROOT / "config" / "faults-chaos.toml")
    assert chaos.up.loss == 0.03 and chaos.down.loss == 0.08 and chaos.up.reorder
    assert chaos.down.corrupt == 0.02          # [link] applies to both, [downlink] overrides
    assert chaos.restarts[0].at_s == 40.0 and chaos.restarts[0].down_s == 0.8
    assert chaos.sensor.spike_prob == 0.002 and chaos.sensor.stuck[0][0] == Window(50.0, 53.0)
    bursty = load_faults(ROOT / "config" / "faults-bursty.toml")
    assert bursty.up.burst_enter == 0.02 and bursty.down.burst_enter == 0.0
    for f in files:
        load_faults(f)


@pytest.mark.parametrize("text,field", [
    ("[link]\nloss = 2\n", "link.loss"),
    ("[uplink]\nlos = 0.1\n", "uplink.los"),
    ("[[blackout]]\nstart_s = 3\nend_s = 1\n", "blackout[0].end_s"),
    ("[[restart]]\ndown_s = 1\n", "restart[0]"),
    ("[sensor]\nspike_adc = 5000\n", "sensor.spike_adc"),
    ("bogus = 1\n", "bogus"),
])
def test_bad_profile_names_field(tmp_path: Path, text: str, field: str) -> None:
    p = tmp_path / "f.toml"
    p.write_text(text)
    with pytest.raises(ConfigError) as e:
        load_faults(p)
    assert field in str(e.value) and str(p) in str(e.value)


def test_occlusion_window_hides_tag(floor_toml: Path) -> None:
    import cv2
    prof = FaultProfile(occlusions=(Window(1.0, 2.0),))
    w = World(load_arena(ROOT / "arenas" / "paper-like.toml"), load_floor(floor_toml),
              load_testbed(), (70.0, 20.0, math.radians(90)), WorldSettings(faults=prof))
    det = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50))
    seen = []
    for _ in range(3):
        _c, ids, _r = det.detectMarkers(w.frame())
        seen.append(10 in (ids.ravel().tolist() if ids is not None else []))
        w.step(1000)
    assert seen == [True, False, True]
    occl = [r for r in w.truth_records if r["type"] == "occlusion"]
    assert [(r["t_ms"], r["on"]) for r in occl] == [(1000, True), (2000, False)]
    frames = [r for r in w.truth_records if r["type"] == "frame"]
    assert [r["tag_visible"] for r in frames] == seen


def test_blackout_injected_at_run_time(floor_toml: Path) -> None:
    """``World.inject_blackout`` (POST /fault on a running emulator): the radio is quiet from
    the moment of the call for the given time, in both directions, and the truth log says so
    like a scheduled window; a bad duration is refused and changes nothing."""
    w = World(load_arena(ROOT / "arenas" / "paper-like.toml"), load_floor(floor_toml),
              load_testbed(), (70.0, 20.0, math.radians(90)), WorldSettings(camera=False))
    heard = []
    for _ in range(5):
        w.step(100)
        heard.append(len(w.receive_from_car()))
    assert all(n > 0 for n in heard)            # the car talks (ADC batches at 30 Hz)
    with pytest.raises(ValueError, match="duration"):
        w.inject_blackout(0.0)
    with pytest.raises(ValueError, match="duration"):
        w.inject_blackout(math.nan)
    assert w.inject_blackout(1.0) == (0.5, 1.5)
    quiet = []
    for _ in range(15):
        w.step(100)
        quiet.append(len(w.receive_from_car()))
    assert quiet[:10] == [0] * 10 and all(n > 0 for n in quiet[11:])
    recs = [(r["t_ms"], r["on"]) for r in w.truth_records if r["type"] == "blackout"]
    assert recs == [(500, True), (1500, False)]
    dropped = [r for r in w.truth_records if r.get("type") == "drop"]
    assert dropped and all(r.get("why", r.get("reason")) == "blackout" for r in dropped)
