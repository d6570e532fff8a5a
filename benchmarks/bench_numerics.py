"""Numerical core: HJ value function, Poisson factor/solve, and the hj_reachability peer.

``python -m benchmarks --only numerics --out numerics.md`` runs this section alone.
"""

from __future__ import annotations

import contextlib
import functools
import json
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
ARENA = ROOT / "arenas" / "paper-like.toml"
TARGET = (70.21, 70.21)
MARGIN = 1.9 + 0.5  # the plan CLI's inflation at h = 1


T = TypeVar("T")


def _median_time(fn: Callable[[], T], n: int) -> tuple[float, T]:
    ts = []
    out = fn()  # warm-up run, not timed
    for _ in range(n):
        t0 = time.perf_counter()
        out = fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts), out


def _one_core() -> set[int] | None:
    """Pin this process to one core (returns the previous affinity)."""
    try:
        prev = os.sched_getaffinity(0)
        os.sched_setaffinity(0, {min(prev)})
        return prev
    except (AttributeError, OSError):
        return None


def _jit_compile_s() -> float:
    """Compile time of the kernels in a fresh process with an empty numba cache."""
    with tempfile.TemporaryDirectory() as d:
        env = dict(os.environ, NUMBA_CACHE_DIR=d)
        code = ("import time; t=time.perf_counter(); import groundstation.planning.paths, groundstation.planning.hj as h;"
                " h.warm_up(); print(time.perf_counter()-t)")
        r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                           timeout=600, cwd=ROOT, check=True)
        return float(r.stdout.strip().splitlines()[-1])


def _peer(timeout_s: float) -> dict[str, float] | str:
    """hj_reachability on the same grid, one core, in a subprocess."""
    try:
        import hj_reachability  # noqa: F401
    except ImportError:
        return "hj_reachability is not installed (pip install -e '.[bench]')"
    env = dict(os.environ, XLA_FLAGS="--xla_cpu_multi_thread_eigen=false "
               "intra_op_parallelism_threads=1", JAX_PLATFORMS="cpu", OMP_NUM_THREADS="1")
    code = "from benchmarks.bench_numerics import _peer_main; _peer_main()"
    try:
        r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                           text=True, timeout=timeout_s, cwd=ROOT)
    except subprocess.TimeoutExpired:
        return f"did not finish within {timeout_s:.0f} s"
    if r.returncode != 0:
        tail = (r.stderr.strip().splitlines() or ["?"])[-1]
        return f"failed: {tail}"
    return dict(json.loads(r.stdout.strip().splitlines()[-1]))


def _peer_main() -> None:
    """Reach-avoid tube with hj_reachability to convergence; prints JSON timings."""
    with contextlib.suppress(AttributeError, OSError):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    import hj_reachability as hj
    import jax.numpy as jnp

    from groundstation.planning.arena import clearance, load_arena

    rho = 15.0
    arena = load_arena(ARENA)

    class Car(hj.ControlAndDisturbanceAffineDynamics):  # type: ignore[misc,unused-ignore]
        def __init__(self) -> None:
            super().__init__("min", "max", hj.sets.Box(jnp.array([-1.0 / rho]), jnp.array([1.0 / rho])),
                             hj.sets.Box(jnp.zeros(1), jnp.zeros(1)))

        def open_loop_dynamics(self, state: Any, time: Any) -> Any:
            return jnp.array([jnp.cos(state[2]), jnp.sin(state[2]), 0.0])

        def control_jacobian(self, state: Any, time: Any) -> Any:
            return jnp.array([[0.0], [0.0], [1.0]])

        def disturbance_jacobian(self, state: Any, time: Any) -> Any:
            return jnp.zeros((3, 1))

    n, nth = 141, 72
    grid = hj.Grid.from_lattice_parameters_and_boundary_conditions(
        hj.sets.Box(jnp.array([0.0, 0.0, 0.0]), jnp.array([140.0, 140.0, 2 * np.pi])),
        (n, n, nth + 1), periodic_dims=2)
    # grid axes are (x, y, theta); our arrays are (y, x)
    cl = clearance(arena, 1.0).T  # (x, y)
    X, Y = np.meshgrid(np.arange(n) * 1.0, np.arange(n) * 1.0, indexing="ij")
    target = np.hypot(X - TARGET[0], Y - TARGET[1]) - 2.0
    obstacle = MARGIN - cl
    tv = jnp.asarray(np.repeat(target[:, :, None], grid.shape[2], axis=2))
    ov = jnp.asarray(np.repeat(obstacle[:, :, None], grid.shape[2], axis=2))
    settings = hj.SolverSettings.with_accuracy(
        "low", value_postprocessor=lambda t, v: jnp.maximum(jnp.minimum(v, tv), ov))
    dyn = Car()
    values = jnp.maximum(tv, ov)
    tte = np.full(grid.shape, np.inf)
    t0 = time.perf_counter()
    t = 0.0
    chunk = 5.0
    inside = np.asarray(values) <= 0
    tte[inside] = 0.0
    stalls = 0
    total = inside.size
    while t < 400.0:
        values = hj.step(settings, dyn, grid, -t, values, -(t + chunk), progress_bar=False)
        t += chunk
        now = np.asarray(values) <= 0
        new = now & ~inside
        tte[new] = t
        inside = now
        # converged when the reached set grows by < 1e-4 of the grid per chunk, twice (the
        # level-set front keeps creeping into the unreachable region by numerical diffusion;
        # measured: it never stops growing completely before a 600 s horizon)
        stalls = stalls + 1 if new.sum() < 1e-4 * total else 0
        if stalls >= 2:
            break
    dt = time.perf_counter() - t0
    k = round(math.radians(45.0) / (2 * np.pi / nth))
    print(json.dumps({"seconds": dt, "horizon": t, "tte_15_15_45": float(tte[15, 15, k])}))


def _poisson_times(cls: Any, settings: Any, free: np.ndarray, h: float) -> tuple[float, float]:
    tf, solver = _median_time(lambda: cls(free, h, settings), 3)
    ts, _ = _median_time(lambda: solver.solve(TARGET), 10)
    return tf, ts


def poisson_rows(arena: Any) -> list[tuple[str, str, str, str, str]]:
    """The Poisson growth table: factor and one solve at 141^2 .. 561^2 for each backend,
    beside SuperLU (MMD_AT_PLUS_A, the sparse direct baseline) measured in the same run."""
    from groundstation.planning import poisson
    from groundstation.planning.arena import free_mask
    from groundstation.planning.poisson import PoissonSettings, PoissonSolver

    have_cholmod = poisson._cholmod() is not None
    rows: list[tuple[str, str, str, str, str]] = []
    for h, n in ((1.0, 141), (0.5, 281), (0.25, 561)):
        fm = free_mask(arena, h)
        backends = [("superlu", PoissonSettings(backend="superlu", permc_spec="MMD_AT_PLUS_A")),
                    ("capacitance", PoissonSettings(backend="capacitance")),
                    ("COLAMD", PoissonSettings(backend="superlu", permc_spec="COLAMD"))]
        if have_cholmod:
            backends.insert(0, ("cholmod", PoissonSettings(backend="cholmod")))
        res = {name: _poisson_times(PoissonSolver, st, fm, h) for name, st in backends}
        tf, ts = res["superlu"]
        names = {"cholmod": "CHOLMOD simplicial LDL^T, AMD (the default when installed)",
                 "capacitance": "capacitance matrix + DST",
                 "COLAMD": "SuperLU, COLAMD"}
        for key, label in names.items():
            if key not in res:
                continue
            f, sv = res[key]
            rows.append((f"Poisson factor ({label})", f"{n} x {n}", f"{f * 1e3:.0f} ms",
                         f"SuperLU MMD_AT_PLUS_A {tf * 1e3:.0f} ms", f"{tf / f:.2f}x"))
            rows.append((f"Poisson solve, one point source ({label})", f"{n} x {n}",
                         f"{sv * 1e3:.2f} ms", f"SuperLU MMD_AT_PLUS_A {ts * 1e3:.2f} ms",
                         f"{ts / sv:.2f}x"))
        if not have_cholmod:
            rows.append(("Poisson (CHOLMOD)", f"{n} x {n}", "-", "-",
                         "scikit-sparse not installed"))
    return rows


def hj_threads_rows(free: np.ndarray, n: int = 11) -> list[tuple[str, str, str, str, str]]:
    """HJ on 2 threads against 1 thread in the same run on both cores: the split
    (``HJSettings(threads=2)``: two arcs of the theta circle, boundary planes exchanged once
    per pass) and the wavefront (``thread_mode="wavefront"``, the serial order), the three
    alternated in rotating order (the machine is shared: no variant may meet a quieter moment
    than the others). Medians of wall and CPU time (all threads), the spread of the per-round
    wall ratios, the load average before and after; the split's values against one thread's
    (max, median |dV| over the reached nodes); the wavefront's must be the same bit for bit."""
    from groundstation.planning.hj import HJSettings, solve_value_function

    sts = {"one": HJSettings(threads=1), "split": HJSettings(threads=2),
           "wavefront": HJSettings(threads=2, thread_mode="wavefront")}
    ref = {k: solve_value_function(free, 1.0, TARGET, st) for k, st in sts.items()}
    one, split, wave = ref["one"], ref["split"], ref["wavefront"]
    if not (np.array_equal(one.phi, wave.phi) and one.passes == wave.passes):
        raise AssertionError("HJ wavefront on 2 threads differs from 1 thread")
    m = one.reached()
    if not (split.converged and np.array_equal(split.reached(), m)):
        raise AssertionError("HJ split on 2 threads reaches other nodes than 1 thread")
    dv = np.abs(split.phi - one.phi)[m]
    wall: dict[str, list[float]] = {k: [] for k in sts}
    cpu: dict[str, list[float]] = {k: [] for k in sts}
    keys = list(sts)
    load0 = os.getloadavg()[0]
    for r in range(n):
        for k in keys[r % 3:] + keys[:r % 3]:
            c0, t0 = time.process_time(), time.perf_counter()
            solve_value_function(free, 1.0, TARGET, sts[k])
            wall[k].append(time.perf_counter() - t0)
            cpu[k].append(time.process_time() - c0)
    load1 = os.getloadavg()[0]
    w = {k: statistics.median(v) for k, v in wall.items()}
    c = {k: statistics.median(v) for k, v in cpu.items()}

    def spread(k: str) -> str:
        q = sorted(a / b for a, b in zip(wall["one"], wall[k], strict=True))
        return f"{q[len(q) // 4]:.2f}-{q[(3 * len(q)) // 4]:.2f}"

    grid = "141 x 141 x 72"
    note = f"median of {n} alternated, load {load0:.1f} -> {load1:.1f}"
    return [(f"HJ on 2 threads, split: two arcs of the theta circle, boundary planes exchanged "
             f"once per pass ({split.passes} passes against {one.passes}, "
             f"{split.stats['node_updates'] / 1e6:.2f} M updates against "
             f"{one.stats['node_updates'] / 1e6:.2f} M; |dV| vs 1 thread max {dv.max():.4f}, "
             f"median {np.median(dv):.5f} cm), wall time ({note})", grid,
             f"{w['split'] * 1e3:.0f} ms", f"1 thread {w['one'] * 1e3:.0f} ms",
             f"{w['one'] / w['split']:.2f}x faster (quartiles {spread('split')})"),
            ("HJ on 2 threads, split, CPU time (both threads)", grid,
             f"{c['split'] * 1e3:.0f} ms", f"1 thread {c['one'] * 1e3:.0f} ms",
             f"{c['split'] / c['one']:.2f}x the CPU"),
            (f"HJ on 2 threads, wavefront over the planes (the serial order, values identical, "
             f"{wave.passes} passes), wall time (same run)", grid,
             f"{w['wavefront'] * 1e3:.0f} ms", f"1 thread {w['one'] * 1e3:.0f} ms",
             f"{w['one'] / w['wavefront']:.2f}x faster (quartiles {spread('wavefront')}); "
             f"CPU {c['wavefront'] / c['one']:.2f}x")]


def hj_kernel_rows(free: np.ndarray, n: int = 15) -> list[tuple[str, str, str, str, str]]:
    """The vectorized sweep kernel (``HJSettings(sweep_kernel="vector")``, default) against
    the scalar one in the same run, alternated, one thread: CPU time of the solve
    (``time.thread_time``, less sensitive to the shared machine than wall time), medians and
    the spread of the per-pair ratios; the values, passes and node updates must be the same
    bit for bit (so the load-independent counts do not change: the gain is per update)."""
    from groundstation.planning.hj import HJSettings, solve_value_function

    sts = {"scalar": HJSettings(sweep_kernel="scalar"), "vector": HJSettings()}
    ref = {k: solve_value_function(free, 1.0, TARGET, st) for k, st in sts.items()}
    a, b = ref["scalar"], ref["vector"]
    if not (np.array_equal(a.phi, b.phi) and a.passes == b.passes
            and a.stats["node_updates"] == b.stats["node_updates"]):
        raise AssertionError("HJ vector kernel differs from the scalar one")
    cpu: dict[str, list[float]] = {k: [] for k in sts}
    load0 = os.getloadavg()[0]
    for r in range(n):
        for k in (("scalar", "vector") if r % 2 == 0 else ("vector", "scalar")):
            c0 = time.thread_time()
            solve_value_function(free, 1.0, TARGET, sts[k])
            cpu[k].append(time.thread_time() - c0)
    load1 = os.getloadavg()[0]
    ratios = sorted(x / y for x, y in zip(cpu["scalar"], cpu["vector"], strict=True))
    cs, cv = statistics.median(cpu["scalar"]), statistics.median(cpu["vector"])
    q1, q3 = ratios[len(ratios) // 4], ratios[(3 * len(ratios)) // 4]
    upd = b.stats["node_updates"]
    note = (f"{b.passes} passes and {upd / 1e6:.2f} M node updates both, values identical, "
            f"CPU time, median of {n} alternated, load {load0:.1f} -> {load1:.1f}")
    return [(f"HJ vectorized sweep kernel, 1 thread ({note})", "141 x 141 x 72",
             f"{cv * 1e3:.0f} ms ({cv / upd * 1e9:.1f} ns per update)",
             f"scalar kernel {cs * 1e3:.0f} ms ({cs / upd * 1e9:.1f} ns)",
             f"{statistics.median(ratios):.2f}x faster (quartiles {q1:.2f}-{q3:.2f})")]


def run() -> str:
    import groundstation.planning.hj as hj_mod
    from groundstation.planning.arena import inflate, load_arena
    from groundstation.planning.hj import HJSettings, solve_value_function, warm_up
    from groundstation.planning.paths import extract_path

    rows: list[tuple[str, str, str, str, str]] = []
    growth: list[tuple[str, str, str, str, str]] = []
    jit = _jit_compile_s()
    prev = _one_core()
    try:
        warm_up()
        arena = load_arena(ARENA)
        free = inflate(arena, 1.0, MARGIN)
        grid = "141 x 141 x 72"
        former = HJSettings(band_frac=0.0, exact_radius=0.0)

        def former_solve() -> Any:
            hj_mod._VIABLE.clear()       # the former solver ran viability on every solve
            return solve_value_function(free, 1.0, TARGET, former)

        def first_solve() -> Any:
            hj_mod._VIABLE.clear()
            return solve_value_function(free, 1.0, TARGET, HJSettings())

        t_sl, vf_sl = _median_time(lambda: solve_value_function(free, 1.0, TARGET, HJSettings()), 7)
        t_old, vf_old = _median_time(former_solve, 5)
        t_first, _ = _median_time(first_solve, 5)
        t_up, vf_up = _median_time(
            lambda: solve_value_function(free, 1.0, TARGET, HJSettings(scheme="upwind")), 3)
        sl_passes = vf_sl.passes
        up_passes = vf_up.passes
        upd = vf_sl.stats["node_updates"] / vf_sl.stats["active_nodes"]
        rows.append((f"HJ semi-Lagrangian (banded passes), paper-like, warm, 1 core "
                     f"({sl_passes} passes, {upd:.1f} updates per node)", grid,
                     f"{t_sl * 1e3:.0f} ms", f"former solver {t_old * 1e3:.0f} ms "
                     f"({vf_old.passes} full passes)", f"{t_old / t_sl:.2f}x faster"))
        rows += hj_kernel_rows(free)
        rows.append(("HJ, first target on a mask (viability computed, then cached per mask)",
                     grid, f"{t_first * 1e3:.0f} ms", f"former solver {t_old * 1e3:.0f} ms",
                     f"{t_old / t_first:.2f}x faster"))
        rows.append((f"HJ upwind (the paper's scheme, {up_passes} passes)", grid,
                     f"{t_up * 1e3:.0f} ms", f"semi-Lagrangian {t_sl * 1e3:.0f} ms",
                     f"{t_up / t_sl:.2f}x slower"))
        rs = HJSettings(reverse=True)
        t_rs, vf_rs = _median_time(lambda: solve_value_function(free, 1.0, TARGET, rs), 3)
        rows.append((f"HJ Reeds-Shepp (reverse, switch cost {rs.switch_cost:g} cm; 2 x 72 "
                     f"planes, {vf_rs.passes} passes)", grid, f"{t_rs * 1e3:.0f} ms",
                     f"forward only {t_sl * 1e3:.0f} ms", f"{t_rs / t_sl:.2f}x"))
        for hh in (2.0, 1.0, 0.5):
            fr_h = inflate(arena, hh, 1.9 + 0.5 * hh)
            n_runs = 3 if hh < 1 else 5
            t_h, vf_h = _median_time(functools.partial(solve_value_function, fr_h, hh, TARGET,
                                                       HJSettings()), n_runs)
            nt, ny, nx = vf_h.phi.shape
            growth.append((f"{hh:g} cm x 5 deg", f"{nx} x {ny} x {nt}", f"{nx * ny * nt / 1e6:.2f}",
                           f"{t_h * 1e3:.0f} ms", f"{vf_h.passes}"))
        rows.append(("HJ kernels JIT compile (fresh cache, both schemes)", "tiny", f"{jit:.1f} s",
                     "-", "-"))
        start = (15.0, 15.0, math.radians(45.0))
        t_path, p = _median_time(lambda: extract_path(vf_sl, start), 5)
        rows.append(("path (16)-(17) from (15, 15, 45 deg)", grid, f"{t_path * 1e3:.1f} ms",
                     "-", f"length {p.length:.1f} cm"))
        rows += poisson_rows(arena)
    finally:
        if prev is not None:
            os.sched_setaffinity(0, prev)
    rows += hj_threads_rows(free)
    peer = _peer(timeout_s=900.0)
    if isinstance(peer, dict):
        rows.append(("peer: hj_reachability (JAX CPU, 1 core) reach-avoid tube to convergence",
                     grid, f"{peer['seconds']:.1f} s", f"ours {t_sl * 1e3:.0f} ms",
                     f"{peer['seconds'] / t_sl:.0f}x slower"))
        ours = float(vf_sl.value_at(np.array([start]))[0])
        peer_note = (f"hj_reachability's time to reach from (15, 15, 45 deg), at the 5 s "
                     f"granularity of its tube: {peer['tte_15_15_45']:.0f}; ours {ours:.1f} cm.")
    else:
        rows.append(("peer: hj_reachability", grid, "-", "-", peer))
        peer_note = ""
    lines = [
        "## Numerical core (HJ value function, Poisson)",
        "",
        "Paper-like arena (obstacles inflated by 1.9 + 0.5 cm), target (70.21, 70.21), "
        "rho = 15 cm, 1 cm x 5 deg, solver tolerance 0.01 cm. HJ and Poisson timings pinned "
        "to one core; HJ times include the viability pass and exclude JIT compilation.",
        "",
        "| what | grid | median | baseline (same run) | ratio |",
        "|---|---|---|---|---|",
    ]
    lines += [f"| {a} | {b} | {c} | {d} | {e} |" for a, b, c, d, e in rows]
    lines += ["", "HJ growth with the grid (paper-like arena, obstacles inflated by 1.9 + h/2 cm, "
              "default settings, 1 core, warm):", "",
              "| grid | nodes | million nodes | median | passes |", "|---|---|---|---|---|"]
    lines += [f"| {a} | {b} | {c} | {d} | {e} |" for a, b, c, d, e in growth]
    if peer_note:
        lines += ["", peer_note]
    return "\n".join(lines)
