"""Vehicle kinematics, saturation, collisions; floor sensor noise and the flat top."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from firmware_sim.config import Arena, Circle, Polygon, load_arena, load_floor
from firmware_sim.sensor import FloorSensor, SensorFaults, SensorParams, Window, true_adc
from firmware_sim.vehicle import Vehicle, VehicleParams

QUIET = VehicleParams(heading_noise=0.0, speed_noise=0.0, slip_mean=0.0, slip_sigma=0.0)
EMPTY = Arena("empty", (140.0, 140.0), ())


def _run(v: Vehicle, seconds: float, speed: float, curv: float, dt: float = 0.005) -> None:
    for _ in range(round(seconds / dt)):
        v.step(dt, speed, curv)


def test_turning_circle_saturates_at_min_radius() -> None:
    car = Vehicle(QUIET, EMPTY, (70.0, 50.0, 0.0))
    # ask for a 5 cm radius at 40 cm/s: gets 15 cm at 15 cm/s
    _run(car, 2.0, 40.0, 0.2)
    assert abs(car.state.v - 15.0) < 0.01
    assert abs(car.state.kappa - 1 / 15) < 1e-4
    # one steady full circle: centre at (x, y + 15) of the circle, back near the start point
    xs, ys = [], []
    for _ in range(round(2 * math.pi * 15 / 15 / 0.005)):
        car.step(0.005, 40.0, 0.2)
        xs.append(car.state.x)
        ys.append(car.state.y)
    cx, cy = (max(xs) + min(xs)) / 2, (max(ys) + min(ys)) / 2
    radii = np.hypot(np.array(xs) - cx, np.array(ys) - cy)
    assert abs(radii.mean() - 15.0) < 0.05 and radii.std() < 0.05


def test_actuator_lag_first_order() -> None:
    car = Vehicle(QUIET, EMPTY, (20.0, 70.0, 0.0))
    _run(car, QUIET.tau_speed, 10.0, 0.0)
    assert abs(car.state.v - 10.0 * (1 - math.exp(-1))) < 0.05
    _run(car, 2.0, 10.0, 0.0)
    assert abs(car.state.v - 10.0) < 0.01


def test_noise_and_slip_are_seeded() -> None:
    a = Vehicle(VehicleParams(), EMPTY, (20.0, 70.0, 0.0), seed=5)
    b = Vehicle(VehicleParams(), EMPTY, (20.0, 70.0, 0.0), seed=5)
    c = Vehicle(VehicleParams(), EMPTY, (20.0, 70.0, 0.0), seed=6)
    for car in (a, b, c):
        _run(car, 4.0, 10.0, 0.02)
    assert a.pose == b.pose and a.pose != c.pose
    # slip: it travels less than commanded, by about slip_mean
    assert 0.9 * 37.0 < a.odometer < 40.0


def test_collision_with_obstacle_stops_and_counts() -> None:
    arena = Arena("wall", (140.0, 140.0), (Polygon(((60.0, 0.0), (70.0, 0.0), (70.0, 140.0),
                                                     (60.0, 140.0))), Circle((20.0, 120.0), 5.0)))
    car = Vehicle(QUIET, arena, (40.0, 70.0, 0.0))
    hits = [h for _ in range(1000) if (h := car.step(0.005, 15.0, 0.0)) is not None]
    assert hits == ["obstacle[0]"] and car.collisions == 1
    assert car.state.v == 0.0
    front = car.state.x + QUIET.length / 2
    assert 59.5 < front <= 60.0          # stopped at the obstacle, not through it
    # reversing gets it free, driving in again counts a second collision
    _run(car, 1.0, -10.0, 0.0)
    assert not car.in_contact and car.state.x < 55.0
    _run(car, 3.0, 15.0, 0.0)
    assert car.collisions == 2


def test_wall_and_paper_arena() -> None:
    arena = load_arena(Path(__file__).resolve().parents[2] / "arenas" / "paper-like.toml")
    car = Vehicle(QUIET, arena, (15.0, 15.0, math.radians(-90)))
    _run(car, 3.0, 15.0, 0.0)
    assert car.collisions == 1 and car.state.y - QUIET.length / 2 > -0.01
    # circle post at (105, 35) r 10
    car2 = Vehicle(QUIET, arena, (80.0, 35.0, 0.0))
    hit = None
    for _ in range(1000):
        hit = car2.step(0.005, 15.0, 0.0) or hit
    assert hit == "obstacle[3]" and car2.state.x < 95.0 - 3.4


def test_true_curve_monotone_and_flat_above_185() -> None:
    g = np.arange(0, 256)
    a = true_adc(g)
    assert np.all(np.diff(a[:186]) > 0)
    assert np.all(a[185:] == a[185])
    assert 0 < a[0] < a[185] <= 1023


def test_sensor_noise_sigma_within_5_percent(uniform_floor_toml: Path) -> None:
    floor = load_floor(uniform_floor_toml)
    s = FloorSensor(floor, SensorParams(noise_sigma=12.0), seed=1)
    xs = np.array([s.read(30.0, 70.0, i / 30).adc for i in range(10_000)], dtype=float)
    ideal = float(true_adc(100.0))
    assert abs(xs.mean() - ideal) < 0.5
    print(f"sensor: sigma {xs.std():.3f} ADC over {len(xs)} samples (configured 12)")
    assert abs(xs.std() - 12.0) / 12.0 < 0.05
    # above the working range: gray 230 reads exactly like the flat top
    hi = np.array([s.read(110.0, 70.0, i / 30).adc for i in range(10_000)], dtype=float)
    assert abs(hi.mean() - float(true_adc(185.0))) < 0.5
    assert abs(s.read(110.0, 70.0, 0).adc_true - float(true_adc(255.0))) < 1e-9
    assert abs(hi.std() - 12.0) / 12.0 < 0.05
    # footprint: reading across the edge averages the two grays
    mid = s.gray_at(70.0, 70.0)
    assert 120 < mid < 210


def test_sensor_stuck_and_spike_faults(uniform_floor_toml: Path) -> None:
    floor = load_floor(uniform_floor_toml)
    faults = SensorFaults(stuck=((Window(1.0, 2.0), None), (Window(3.0, 4.0), 77)),
                          spike_prob=0.05, spike_adc=1023)
    s = FloorSensor(floor, SensorParams(), faults, seed=2)
    readings = [(i / 30, s.read(30.0, 70.0, i / 30)) for i in range(150)]
    stuck1 = {r.adc for t, r in readings if 1.0 <= t < 2.0}
    assert len(stuck1) == 1
    assert {r.adc for t, r in readings if 3.0 <= t < 4.0} == {77}
    spikes = [r for t, r in readings if r.fault == "spike"]
    assert spikes and all(r.adc == 1023 for r in spikes)
