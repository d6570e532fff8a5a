"""The algorithm-level harness and the scorecard summary (small grid: h = 2 cm, model = truth)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from groundstation.eval.scorecard import (
    HarnessSettings,
    World,
    arena_start,
    build_world,
    fig3_adc,
    run_harness,
    scorecard_arenas,
    scorecard_markdown,
    summary_rows,
)
from groundstation.planning.discovery import GradientSettings, ReciprocitySettings

ROOT = Path(__file__).resolve().parents[3]
PAPER = ROOT / "arenas" / "paper-like.toml"
START = (15.0, 15.0, math.radians(45.0))


@pytest.fixture(scope="module")
def world() -> World:
    return build_world(PAPER, HarnessSettings(h=2.0, truth_refine=1, pose_noise=0.0))


def test_sensor_chain_inverts_and_saturates(world: World) -> None:
    s = world.settings
    g = np.array([10.0, 80.0, 150.0])
    u, su, sat = world.signal.u_from_adc(fig3_adc(g, s))
    np.testing.assert_allclose(u, world.floormap.u_from_gray(g), rtol=1e-3)
    assert not sat.any() and np.all(su > 0)
    # sigma_u / u grows where the curve flattens (towards the knee)
    assert su[2] / u[2] > su[0] / u[0]
    _, _, sat = world.signal.u_from_adc(fig3_adc(np.array([200.0]), s))
    assert sat.all()
    # the renderer's convention: gray 185 on the 5 cm ring around the source
    ang = np.linspace(0, 2 * np.pi, 36, endpoint=False)
    ring = np.stack([world.source[0] + 5 * np.cos(ang), world.source[1] + 5 * np.sin(ang)], 1)
    assert float(np.mean(world.floormap.gray_from_u(world.u_true(ring)))) == pytest.approx(
        185, abs=6
    )


def test_bayes_run_finds_source_and_strength(world: World) -> None:
    r = run_harness(world, "bayes", START, seed=1)
    assert r.reason.startswith("credible region")
    assert r.error_cm < 2.0
    assert r.strength_estimate == pytest.approx(1.0, rel=0.1)
    assert r.stops <= 8 and r.collisions == 0
    assert r.min_clearance_cm > world.settings.half_width
    assert r.final is not None and r.final.field is not None
    assert r.final.field.sum() == pytest.approx(1.0)
    assert r.samples_used > 10 * r.stops  # samples along the path entered the estimate


def test_reciprocity_and_gradient_runs(world: World) -> None:
    # d = 10 cm on this 2 cm test grid (the default d = 15 cm is tuned on the 1 cm grid and
    # stops after two stops here, where A_eps is four nodes)
    r = run_harness(
        world, "reciprocity", START, seed=0, strategy_settings=ReciprocitySettings(d=10.0)
    )
    assert r.reason.startswith("area") and r.error_cm < 2.0 and r.stops <= 10
    g = run_harness(world, "gradient", START, seed=0)
    assert g.reason.startswith("I = ") and g.error_cm < 6.0 and g.collisions == 0
    assert len(g.strategy.gradients) >= 1
    # the "fit" preset: the source fitted to the stops' ADC readings (steps and estimate)
    f = run_harness(world, "gradient", START, seed=0,
                    strategy_settings=GradientSettings.preset("fit"))
    assert "best fit" in f.reason and f.error_cm < 3.0 and f.stops <= 20
    assert f.collisions == 0 and len(f.strategy.fits) >= 3


def test_scorecard_arenas_and_summary() -> None:
    arenas = scorecard_arenas(ROOT / "arenas")
    assert arenas[0].name == "paper-like.toml" and len(arenas) >= 5
    for a in arenas:
        x, y, th = arena_start(a)
        assert 0 < x < 140 and 0 < y < 140 and -math.pi <= th <= math.pi
    rows = [
        {
            "arena": "a",
            "algorithm": "bayes",
            "error_cm": e,
            "stops": s,
            "travel_cm": t,
            "collisions": 0,
        }
        for e, s, t in [(1.0, 2, 10.0), (3.0, 4, 30.0), (7.0, 3, 20.0)]
    ]
    (s,) = [r for r in summary_rows(rows) if r["arena"] == "a"]
    assert s["success"] == pytest.approx(2 / 3) and s["median_error_cm"] == 3.0
    assert s["median_stops"] == 3.0 and s["median_travel_cm"] == 20.0
    md = scorecard_markdown(summary_rows(rows), "harness", 3)
    assert "NOT whole missions" in md and "| a | bayes | 3 |" in md
    assert s["repeat_runs"] == 0 and md.splitlines()[4].endswith("| 0 |")
    rows[1]["repeat_stops"] = 2
    (s,) = [r for r in summary_rows(rows) if r["arena"] == "a"]
    assert s["repeat_runs"] == 1
    assert "runs with unexplained repeat stops" in scorecard_markdown(summary_rows(rows),
                                                                     "harness", 3)
