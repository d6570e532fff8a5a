"""The multi-source Bayesian mode (bayes-multi) and the compiled decision kernels of the
Bayesian modes, against slow references; a small harness study of the acceptance."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import pytest

from groundstation.planning.discovery import (
    BayesMultiSettings,
    BayesSettings,
    DiscoveryProblem,
    make_strategy,
)
from groundstation.planning.discovery.bayes import Bayes, pairwise_information
from groundstation.planning.discovery.bayes.kernels import leg_bins
from groundstation.planning.discovery.bayes.multi import BayesMulti, match_sources
from tests.planning.discovery.reference import DenseGreen, box_mask, sample

H = 2.0


@pytest.fixture(scope="module")
def world() -> tuple[np.ndarray, DenseGreen]:
    free = box_mask(26, 28)
    return free, DenseGreen(free, H)


def _problem(free: np.ndarray, green: DenseGreen) -> DiscoveryProblem:
    return DiscoveryProblem(free=free, h=H, green=green, start=(6.0, 6.0, 0.0), clearance_cm=2.5)


def _serpentine() -> np.ndarray:
    pts = []
    for k, y in enumerate(np.arange(6.0, 46.0, 6.0)):
        xs = np.arange(6.0, 50.0, 1.0)
        pts += [(x, y) for x in (xs if k % 2 == 0 else xs[::-1])]
    return np.array(pts)


def _feed(b: Bayes, u: np.ndarray, path: np.ndarray, seed: int, rel: float = 0.05) -> None:
    rng = np.random.default_rng(seed)
    for k, (x, y) in enumerate(path):
        uz = sample(u, H, (x, y)) * math.exp(rng.normal(0, rel))
        b.observe_sample(float(x), float(y), uz, rel * uz, False, k / 30)


def _multi(free: np.ndarray, green: DenseGreen) -> BayesMulti:
    s = BayesMultiSettings(base=BayesSettings(sample_lattice=None, candidate_spacing=8.0),
                           cell_cm=4.0, triple_cells=16, local_cm=12.0)
    b = make_strategy("bayes-multi", _problem(free, green), s)
    assert isinstance(b, BayesMulti)
    return b


@pytest.mark.parametrize("truth", [
    [(30.1, 30.9, 1.0), (13.2, 15.3, 0.5)],
    [(25.3, 22.1, 1.0)],
])
def test_number_of_sources_positions_and_strengths(
    world: tuple[np.ndarray, DenseGreen], truth: list[tuple[float, float, float]]
) -> None:
    free, green = world
    u = np.sum([c * green.field((x, y), 1.0) for x, y, c in truth], axis=0)
    b = _multi(free, green)
    _feed(b, u, _serpentine(), seed=1)
    pk = b.k_posterior()
    assert pk.sum() == pytest.approx(1.0, abs=1e-12)
    assert int(np.argmax(pk)) + 1 == len(truth) and pk[len(truth) - 1] > 0.95
    est = b.estimate()
    assert len(est.sources) == len(truth) and est.k_posterior == tuple(pk)
    errs = match_sources(truth, list(est.sources))
    assert max(errs) < 2.5
    # strengths: matched by position, within 25 % (the strongest first)
    assert est.sources[0][2] == pytest.approx(max(c for _, _, c in truth), rel=0.25)
    g = b.posterior_grid()
    assert g.sum() == pytest.approx(1.0) and not g[~free].any()
    # the prior on the strengths: every K >= 2 hypothesis that carries weight has its
    # sources within 1:max_ratio; a pair 1:8 is pushed down by 1e6 nats
    f = b.fit()
    for k in (2, 3):
        lw, cs = f.logw[k - 1], f.strengths[k - 1]
        live = lw > lw.max() - 1e5
        assert live.any() and np.all(cs[live].max(axis=1) / cs[live].min(axis=1)
                                     <= b.msettings.max_ratio * (1 + 1e-9))
    lev = b._ratio_prior(np.zeros(2), np.log(np.array([[1.0, 0.5], [1.0, 0.125]])))
    assert list(lev) == [0.0, -1e6]
    # the decisions' hypotheses: each K next to the most probable one raised to k_floor of
    # the mass before the draws are normalized (with both raised, each holds floor / (1 +
    # 2 floor))
    kmap = int(np.argmax(pk))
    idx, w = b.hypotheses()
    sizes = np.cumsum([0] + [lw.size for lw in f.logw])
    kk = np.searchsorted(sizes, idx, side="right") - 1
    nb = [k for k in (kmap - 1, kmap + 1) if 0 <= k < len(pk) and f.logw[k].size]
    # (with K = 1 the most probable, the rival pairs stand in for the K = 2 floor)
    raised = [k for k in nb if not (kmap == 0 and b.msettings.rivals > 0)]
    fl = b.msettings.k_floor
    for k in raised:
        assert w[kk == k].sum() >= fl / (1 + len(nb) * fl) - 2.0 / b.settings.n_hypotheses
    # the serpentine measured off the flat top all round: no pair other than the best one
    # (K = 2) or merged into the single source (K = 1) fits within rival_nats
    assert f.rivals == []
    if len(truth) == 2:
        # the rival rule itself: against a wrong "best" pair the true pair's cells come
        # back as a rival, polished onto the truth and fitting better; against the true
        # best pair they are the same pair and no rival
        b.msettings = dataclasses.replace(b.msettings, local_cm=60.0)
        data = b._bins()
        node = [int(np.argmin(np.hypot(*(b.nodes - np.array([x, y])).T))) for x, y, _ in truth]
        cells = b._cell_of_node[np.array(node)][None, :]
        ll, _, lc = b._exact(data, b.cell_node[cells], np.log([[1.0, 1.0]]))
        wrong = (np.array([int(np.argmin(np.hypot(*(b.nodes - np.array(q)).T)))
                           for q in ((46.0, 46.0), (8.0, 44.0))]), np.array([1.0, 1.0]))
        riv = b._rivals(data, cells, ll, lc, f.polished[0], wrong)
        assert len(riv) == 1 and riv[0][2] > 0.0
        assert max(match_sources(truth, [tuple(p) for p in b.nodes[riv[0][0]]])) < 2.5
        assert b._rivals(data, cells, ll, lc, f.polished[0], f.polished[1]) == []
    # the serpentine passed within 6 cm of every source: nothing left to confirm
    assert b._unconfirmed() is None


def test_exact_likelihood_kernel_matches_the_slow_reference(
    world: tuple[np.ndarray, DenseGreen],
) -> None:
    """fit_tuples (Newton in ln c on the bins' own terms: log-normal, censored, the ADC
    bins' tables) against the likelihood written out from the single-source mode's bins and
    maximized by scipy; its Laplace evidence against a quadrature over ln c."""
    from scipy.optimize import minimize
    from scipy.special import log_ndtr

    from groundstation.planning.discovery import AdcModel

    free, green = world
    truth = [(30.1, 30.9, 1.0), (13.2, 15.3, 0.5)]
    u = np.sum([c * green.field((x, y), 1.0) for x, y, c in truth], axis=0)
    usat = 0.6 * float(sample(u, H, (30.1, 30.9)))
    adc = AdcModel(adc_mean=lambda q: 900.0 * (1.0 - np.exp(-np.asarray(q) / usat)),
                   sigma_adc=8.0, adc_saturation=900.0 * (1.0 - math.exp(-1.0)))
    prob = dataclasses.replace(_problem(free, green), u_saturation=usat,
                               u_floor=usat * 0.05, adc_model=adc)
    b = BayesMulti(prob, BayesMultiSettings(base=BayesSettings(sample_lattice=None),
                                            triple_cells=16))
    rng = np.random.default_rng(4)
    for k, (x, y) in enumerate(_serpentine()[::3]):
        uz = sample(u, H, (x, y)) * math.exp(rng.normal(0, 0.05))
        b.observe_sample(float(x), float(y), uz, 0.05 * uz, bool(uz >= usat), k / 30)
    b._process()
    assert b._obs and b._adc_obs and b._cens_obs  # every kind of bin is there

    def rows(pts: Sequence[tuple[float, ...]]) -> np.ndarray:
        return np.array([green.solve_many(np.array([p[:2]]))[0][free] for p in pts])

    g_all = [rows(o) for o in (b._obs, b._cens_obs, b._adc_obs)]

    def ref_ll(nodes: np.ndarray, lc: np.ndarray) -> float:
        c = np.exp(lc)
        gu, gc, ga = (g[:, nodes] for g in g_all)
        o, cz = np.array(b._obs), np.array(b._cens_obs)
        ll = -0.5 * float(np.sum(o[:, 3] * (o[:, 2] - np.log(gu @ c)) ** 2))
        ll += float(log_ndtr(cz[:, 4] * (np.log(gc @ c) - cz[:, 2]) / cz[:, 3]).sum())
        return ll + float(b._adc_loglik(np.log(ga @ c), np.zeros(1))[0])

    f = b.fit()
    lo, hi = b.l_lo, b.l_hi
    for k, j in ((2, 0), (2, 7), (1, 0)):
        nodes = f.nodes[k - 1][np.argsort(f.logw[k - 1])[::-1][j]]
        ll, lev, c = b.tuple_loglik(nodes)
        best = max((minimize(lambda x, nd=nodes: -ref_ll(nd, x), np.full(k, x0),
                             method="L-BFGS-B",
                             bounds=[(lo, hi)] * k) for x0 in (lo + 0.5, hi - 0.5)),
                   key=lambda r: -r.fun)
        assert ll == pytest.approx(-best.fun, abs=2e-3)
        assert ref_ll(nodes, np.log(c)) == pytest.approx(ll, abs=1e-3)
        if k == 1:
            grid = np.linspace(lo, hi, 2001)
            lg = np.array([ref_ll(nodes, np.array([g])) for g in grid])
            quad = float(lg.max() + np.log(np.trapezoid(np.exp(lg - lg.max()), grid)))
            assert lev == pytest.approx(min(quad - math.log(hi - lo), ll), abs=0.05)


def _bayes(free: np.ndarray, green: DenseGreen) -> Bayes:
    s = BayesSettings(sample_lattice=None, candidate_spacing=6.0, n_hypotheses=60)
    b = make_strategy("bayes", _problem(free, green), s)
    assert isinstance(b, Bayes)
    return b


def _legs_reference(b: Bayes) -> list[tuple[np.ndarray, np.ndarray]]:
    """The legs as the decision cut them before the compiled kernel: one chain per
    candidate in Python."""
    import scipy.sparse.csgraph as csgraph

    g, s = b.geo, b.settings
    k = g.nearest_node(b.pose[:2])
    dist, pred = csgraph.dijkstra(g.graph, directed=False, indices=k, return_predecessors=True)
    fi, fj = b._geo_ij
    hop = math.hypot(fj[k] * b.h - b.pose[0], fi[k] * b.h - b.pose[1])
    out = []
    for node in b._cand_node:
        chain, v = [], int(node)
        while v >= 0:
            chain.append(v)
            if v == k:
                break
            v = int(pred[v])
        if node < 0 or not np.isfinite(dist[node]) or v != k:
            out.append((np.zeros(0, dtype=np.int64), np.zeros(0)))
            continue
        ch = np.array(chain[::-1], dtype=np.int64)
        step = np.empty(ch.size)
        step[0] = hop
        step[1:] = dist[ch[1:]] - dist[ch[:-1]]
        bb = np.floor((dist[ch] + hop) / s.bin_cm).astype(np.int64)
        first = np.concatenate([[True], bb[1:] != bb[:-1]])
        out.append((ch[first], np.add.reduceat(step, np.flatnonzero(first)) / s.bin_cm))
    return out


def test_decision_kernels_match_the_python_reference(
    world: tuple[np.ndarray, DenseGreen],
) -> None:
    free, green = world
    u = green.field((33.3, 29.1), 1.0)
    b = _bayes(free, green)
    _feed(b, u, _serpentine()[:40], seed=3)
    b.observe_pose((20.3, 8.2, 0.4))
    ref_legs = _legs_reference(b)
    _, legs = b.legs()
    assert len(legs) == len(ref_legs)
    for (n1, b1), (n2, b2) in zip(legs, ref_legs, strict=True):
        np.testing.assert_array_equal(n1, n2)
        np.testing.assert_allclose(b1, b2, rtol=1e-12)
    # the compiled bound of every leg against pairwise_information, leg by leg
    ig = b.leg_information()
    ends = b._cand_node
    used = np.unique(np.concatenate([ends[ends >= 0], *[nd for nd, _ in legs]]))
    pos = np.full(b._geo_ij[0].size, -1)
    pos[used] = np.arange(used.size)
    f, w, var_model, noise = b._predicted(used)
    n_bin = max(1.0, b.settings.bin_cm / (b.problem.speed / b.settings.sample_rate_hz))
    var_move, var_stop = noise / n_bin + var_model, noise / b.settings.stop_samples + var_model
    for c, (nodes, bins) in enumerate(legs):
        pts = np.append(pos[nodes], pos[ends[c]])
        prec = np.append(bins / var_move[pos[nodes]], 1.0 / var_stop[pos[ends[c]]])
        assert ig[c] == pytest.approx(pairwise_information(f[pts], prec, w), rel=1e-9, abs=1e-12)
    # branch and bound: the best candidate is the same, its value exact, the rest skipped
    tt = b.travel_times()
    pruned = b.leg_information(tt=tt, keep=1)
    assert int(np.nanargmax(pruned / tt)) == int(np.argmax(ig / tt))
    ok = np.isfinite(pruned)
    np.testing.assert_allclose(pruned[ok], ig[ok], rtol=1e-12)
    # leg_bins on a hand-made tree: 0 <- 1 <- 2 <- 3, steps of 1.5 cm, bins of 2 cm
    pred = np.array([-9999, 0, 1, 2])
    dist = np.array([0.0, 1.5, 3.0, 4.5])
    ptr, nodes, bins = leg_bins(pred, dist, 0.5, np.array([3, -1, 0]), 0, 2.0)
    assert list(ptr) == [0, 3, 3, 4]
    # distances from the car 0.5, 2, 3.5, 5 cm: bins 0, 1, 1, 2 (hop 0.5 cm to the root)
    assert list(nodes) == [0, 1, 3, 0]
    np.testing.assert_allclose(bins, [0.5 / 2, 3.0 / 2, 1.5 / 2, 0.5 / 2])


def test_match_sources() -> None:
    assert match_sources([(0, 0), (10, 0)], [(10, 1), (0, 2)]) == [2.0, 1.0]
    assert match_sources([(0, 0), (10, 0)], [(1, 0)]) == [1.0, 9.0]
    assert match_sources([(0, 0)], []) == [math.inf]


def test_bad_settings_and_arena_sources() -> None:
    from groundstation.planning.arena import ArenaError, parse_arena

    free = box_mask(8, 8)
    with pytest.raises(ValueError, match="k_max"):
        BayesMulti(_problem(free, DenseGreen(free, H)), BayesMultiSettings(k_max=4))
    doc = {"name": "t", "size": [100.0, 100.0],
           "sources": [{"position": [20.0, 30.0]}, {"position": [60.0, 50.0], "strength": 2.0}]}
    a = parse_arena(doc)
    assert [s.position for s in a.sources] == [(20.0, 30.0), (60.0, 50.0)]
    assert a.source == a.sources[0] and a.sources[1].strength == 2.0
    bads: list[tuple[dict[str, Any], str]] = [
        ({"sources": []}, "sources"),
        ({"sources": [{"position": [20.0, 30.0]}, {"position": [200.0, 5.0]}]},
         "sources\\[1\\].position"),
        ({"sources": [{"position": [20.0, 30.0], "strength": 0}]}, "sources\\[0\\].strength"),
        ({"source": {"position": [1.0, 1.0]}, "sources": [{"position": [2.0, 2.0]}]},
         "sources"),
    ]
    for bad, field in bads:
        with pytest.raises(ArenaError, match=field):
            parse_arena({"name": "t", "size": [100.0, 100.0], **bad}, "a.toml")


@pytest.mark.parametrize(("argv", "names"), [
    (["arena", "render", "--source", "70,70", "--source", "40,90,-1", "--out", "f.png"],
     "--source 40,90,-1"),
    (["arena", "render", "--source", "70,70,x", "--out", "f.png"], "--source"),
    (["arena", "render", "--source", "70,70", "--source", "31,40", "--out", "f.png"],
     "obstacle"),
    (["sim", "--source", "70,70", "--source", "40,90,0", "--start", "15,15,45"],
     "--source 40,90,0"),
    (["sim", "--source", "70,70", "--source", "30,40", "--start", "15,15,45", "--faults",
      "none.toml"], "none.toml"),
])
def test_several_sources_bad_flags(argv: list[str], names: str, tmp_path: Any) -> None:
    """One line naming the flag, exit 2, no output written."""
    import subprocess
    import sys
    from pathlib import Path

    from groundstation import resources

    exe = Path(sys.executable).parent / "groundstation"
    argv = [a if a != "f.png" else str(tmp_path / "f.png") for a in argv]
    argv = [argv[0], *(["render"] if argv[0] == "arena" else []),
            "--arena", str(resources.arena("paper-like")),
            *argv[2 if argv[0] == "arena" else 1:]]
    r = subprocess.run([str(exe), *argv], capture_output=True, text=True, timeout=120,
                       cwd=tmp_path)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and names in lines[0], r.stderr
    assert not (tmp_path / "f.png").exists()
