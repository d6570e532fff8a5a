"""``simulate(...)``: a whole mission in lockstep with ``firmware-sim --lockstep``.

1. the floor is rendered (``groundstation arena render``) into a work folder from the arena
   and the true source, as one prints the real floor;
2. the emulated car's cal.toml is made by calibration (see :mod:`~groundstation.sim.emucal`);
3. ``firmware-sim --lockstep`` starts as a subprocess; each step of 1/30 s sends the last
   command's bytes, advances the world, and brings back the bytes the car radioed and the
   camera frame, which the ground station's tracker reads: the rendered gray pixels as they
   are (no JPEG encode and decode, which cost more than rendering and tracking together),
   or JPEG with ``jpeg_frames=True`` (as a real camera's MJPEG);
4. the same executive as ``run`` works on a virtual clock that jumps to the world's time; it
   waits for the planning worker before each tick, so a value function costs no virtual time
   and every run is identical.

The ground station gets the arena without its source; the true source is used only to render
the floor and, at the end, to score the estimate.
"""

from __future__ import annotations

import contextlib
import itertools
import math
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from groundstation import resources
from groundstation.clock import VirtualClock
from groundstation.geometry import polyline_length
from groundstation.mission.contracts import MissionReport, Phase, Reporter, StatsJob, StatsResult
from groundstation.mission.ground import LinkSide
from groundstation.mission.station import InputError, MissionSettings, build_station
from groundstation.sim.lockstep import LockstepClient, start_spare
from groundstation.vision.sources import FrameStats

__all__ = ["DEFAULT_TESTBED", "render_floor", "simulate"]

DEFAULT_TESTBED = resources.testbed()
STEPS_PER_S = 30
_LOCKSTEP_IDS = itertools.count()
#: missions this process has run (from the second on, each starts the next one's emulator)
_MISSIONS = itertools.count()
SUCCESS_CM = 6.0


def render_floor(arena: str | Path, source: tuple[float, float], strength: float,
                 folder: Path,
                 sources: list[tuple[float, float, float]] | None = None) -> Path:
    """The floor of ``arena`` with the true source (or ``sources`` (x, y, c)), rendered into
    ``folder`` as ``groundstation arena render`` does (as one prints the real floor); returns
    the floor.toml path."""
    from groundstation.io.floorfile import write_floor_files
    from groundstation.planning.arena import load_arena
    from groundstation.planning.floor import FloorSettings
    from groundstation.planning.floor import render_floor as render

    the_arena = load_arena(arena)
    image = render(the_arena, (float(source[0]), float(source[1])), strength, FloorSettings(),
                   sources=sources)
    return write_floor_files(folder / "floor.png", image, the_arena.name)


def cached_floor(arena: str | Path, source: tuple[float, float], strength: float,
                 cache: Path, sources: list[tuple[float, float, float]] | None = None
                 ) -> Path:
    """:func:`render_floor` once per (arena file's bytes, source, strength, ``sources``, floor
    settings, the renderer's own source files): later missions on the same floor (a
    scorecard's seeds) reuse the files in ``cache/KEY/``. Written into a fresh folder and
    renamed into place, so concurrent missions never see half a floor. Returns the
    floor.toml path."""
    import hashlib
    import shutil

    from groundstation.planning import arena as arena_mod
    from groundstation.planning import floor as floor_mod
    from groundstation.planning import poisson as poisson_mod

    # the code that renders the floor is part of the key: a changed renderer renders anew
    code = [Path(str(m.__file__)).read_bytes() for m in (arena_mod, floor_mod, poisson_mod)]
    key = hashlib.sha256(b"\0".join([
        Path(arena).read_bytes(), repr((float(source[0]), float(source[1]))).encode(),
        repr(float(strength)).encode(),
        repr(None if sources is None else [tuple(map(float, q)) for q in sources]).encode(),
        repr(floor_mod.FloorSettings()).encode(), *code]
    )).hexdigest()[:20]
    final = cache / key
    if (final / "floor.toml").is_file():
        return final / "floor.toml"
    cache.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{key}-", dir=cache))
    try:
        render_floor(arena, source, strength, tmp,      # floor.toml names floor.png relatively
                     sources=sources)
        with contextlib.suppress(OSError):    # another mission put the same floor there first
            tmp.rename(final)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return final / "floor.toml"


def mission_metadata(*, mode: str, algorithm: str, arena: str | Path, floor: str | Path,
                     calibration: str | Path, testbed: str | Path,
                     start: tuple[float, float, float] | None,
                     source: tuple[float, float] | None = None) -> dict[str, str]:
    """What ``groundstation replay`` needs to rebuild the ground station from the log alone:
    the files' texts (the arena without its ``[source]`` table, as the ground station saw it)."""
    import json as _json

    lines = Path(arena).read_text().splitlines()
    kept: list[str] = []
    skip = False
    for ln in lines:
        st = ln.strip()
        if st.startswith("["):
            skip = st == "[source]"
        if not skip:
            kept.append(ln)
    md = {"mode": mode, "algorithm": algorithm, "arena_toml": "\n".join(kept) + "\n",
          "floor_toml": Path(floor).read_text(), "cal_toml": Path(calibration).read_text(),
          "testbed_toml": Path(testbed).read_text(),
          "start": _json.dumps(list(start) if start is not None else None)}
    if source is not None:
        md["true_source"] = _json.dumps(list(source))
    return md


def _adc_args(extra: list[str]) -> list[str]:
    """The emulator options that change the car's ADC curve (``--adc-noise S``): the cached
    calibration depends on them and on nothing else (not the camera's)."""
    out = []
    for i, a in enumerate(extra):
        if a.startswith("--adc-noise"):
            out.append(a)
            if "=" not in a and i + 1 < len(extra):
                out.append(extra[i + 1])
    return out


def simulate(*, arena: str | Path, source: tuple[float, float], start: tuple[float, float, float],
             algorithm: str = "bayes", strength: float = 1.0, seed: int = 0,
             faults: str | Path | None = None, work: str | Path | None = None,
             log_path: str | Path | None = None, testbed: str | Path = DEFAULT_TESTBED,
             settings: MissionSettings | None = None, say: Callable[[str], None] = print,
             cache: str | Path | None = None, frame_every: int = 1,
             emulator_args: list[str] | None = None,
             report: Reporter | None = None,
             camera_calibration: str | Path | None = None,
             sensor_offset: tuple[float, float] | None = None,
             metadata: dict[str, str] | None = None, jpeg_frames: bool = False,
             camera: bool = True,
             sources: list[tuple[float, float, float]] | None = None,
             spare: bool | None = None) -> dict[str, Any]:
    """Run one mission in lockstep; returns the result dict (see ``groundstation sim``).

    ``sources`` (x, y, c): several true sources instead of ``source``/``strength`` (the
    floor prints the sum of their signals); the result then has ``source_errors_cm`` (each
    true source's error to its matched estimate, or to the nearest when the number of
    estimates differs), ``k_correct``, and ``error_cm`` is the largest of them (inf when
    the number is wrong).
    ``start`` is (x cm, y cm, theta degrees). ``work`` keeps the rendered floor and the log
    (a temporary folder when None); ``cache`` keeps the emulated car's calibration (default:
    a folder in the system's temporary directory). ``report`` is called with the
    :class:`~groundstation.mission.contracts.MissionReport` once the mission has ended.
    ``sensor_offset`` overrides the ground station's idea of the testbed's ``[car]
    sensor_offset`` (the emulated car always uses the testbed's). ``metadata`` is added to
    the log's metadata record (``station_toml``). ``jpeg_frames``: the emulator sends its frames
    JPEG-encoded (the camera's ``jpeg_quality``) instead of raw. ``camera=False`` is a speed
    baseline only: the emulator runs without its camera (``--no-camera``) and the executive is
    given the emulator's true pose every step instead of the tracker's (nothing is tracked).
    ``spare``: True: take the spare emulator an earlier mission of this process started
    (its imports done: the setup waits only for the World) and start the next mission's
    during this one (at its first wait for a decision or a plan, when a core is idle;
    :func:`~groundstation.sim.lockstep.start_spare`); False: neither, the emulator is a
    process of its own; None (default): take one if there is one, start none (measured under
    load, the spare's imports during a mission cost that mission more than they saved the
    next one's setup). The mission itself is the same either way.
    """
    from groundstation.planning.arena import clearance_at, load_arena
    from groundstation.sim.emucal import emulator_calibration

    wall0 = time.perf_counter()
    next(_MISSIONS)
    take_spare = spare is not False
    spare = bool(spare)
    st_settings = settings or MissionSettings(algorithm=algorithm)
    if st_settings.algorithm != algorithm:
        import dataclasses
        st_settings = dataclasses.replace(st_settings, algorithm=algorithm)
    true_arena = load_arena(arena)
    srcs = ([(float(x), float(y), float(c)) for x, y, c in sources] if sources
            else [(float(source[0]), float(source[1]), float(strength))])
    source = (srcs[0][0], srcs[0][1])
    strength = srcs[0][2]
    for sx, sy, _ in srcs:
        if not (0 <= sx <= true_arena.width and 0 <= sy <= true_arena.height):
            raise InputError(f"--source {sx:g},{sy:g}: outside the arena")
        if clearance_at(true_arena, np.array([(sx, sy)]))[0] <= 0:
            raise InputError(f"--source {sx:g},{sy:g}: inside an obstacle of {arena}")
    tmp: tempfile.TemporaryDirectory[str] | None = None
    if work is None:
        tmp = tempfile.TemporaryDirectory(prefix="gs-sim-")
        work_dir = Path(tmp.name)
    else:
        work_dir = Path(work)
        work_dir.mkdir(parents=True, exist_ok=True)
    cache_dir = Path(cache) if cache is not None else Path(tempfile.gettempdir()) / "gs-cache"
    log = None
    try:
        floor = cached_floor(arena, source, strength, cache_dir / "floors",
                             sources=srcs if len(srcs) > 1 else None)
        extra = list(emulator_args or [])
        cal = emulator_calibration(cache_dir, testbed, emulator_args=[
            a for a in _adc_args(extra)], say=say)
        clock = VirtualClock()
        if log_path is not None:
            from groundstation.io.log import LogWriter
            md = mission_metadata(
                mode="sim", algorithm=algorithm, arena=arena, floor=floor, calibration=cal,
                testbed=testbed, start=start, source=source)
            md.update(metadata or {})
            log = LogWriter(log_path, clock, metadata=md)
        x0, y0, th0 = start
        args = ["--arena", str(arena), "--floor", str(floor), "--testbed", str(testbed),
                "--start", f"{x0},{y0},{th0}", "--seed", str(seed), *extra]
        if faults is not None:
            args += ["--faults", str(faults)]
        if not camera:
            args.append("--no-camera")
        from groundstation.sim.lockstep import LockstepClient

        # the emulator starts (imports, builds its World and camera) while the station is built
        with LockstepClient(args, wait_ready=False, use_spare=take_spare) as sim:
            station = build_station(arena_path=arena, floor_path=floor, cal_path=cal,
                                    testbed_path=testbed,
                                    start=(x0, y0, math.radians(th0)), settings=st_settings,
                                    say=say, log=log, camera_calibration=camera_calibration,
                                    sensor_offset=sensor_offset)
            try:
                sim.ready()
            except BaseException:
                station.close()
                raise
            result = _run_lockstep(sim, station, clock, log, frame_every,
                                   jpeg_frames=jpeg_frames, camera=camera, spare=spare)
        est = result["estimate"]
        result["error_cm"] = float(math.hypot(est[0] - source[0], est[1] - source[1]))
        if len(srcs) > 1 or result.get("sources_estimate"):
            from groundstation.planning.discovery.bayes.multi import match_sources

            ests = result.get("sources_estimate") or [[est[0], est[1], strength]]
            errs = match_sources(srcs, [tuple(e) for e in ests])
            result["source_errors_cm"] = errs
            result["k_correct"] = len(ests) == len(srcs)
            result["error_cm"] = float(max(errs)) if result["k_correct"] else math.inf
        station.executive.log_event("/mission/summary", result)
        if report is not None:
            report(MissionReport(summary=result, record=station.executive.record,
                                 arena=station.arena, estimate=station.executive.last_estimate,
                                 source=source, h_field=st_settings.discovery_h))
    finally:
        if log is not None:
            log.close()
        if tmp is not None:
            tmp.cleanup()
    result["source"] = [float(source[0]), float(source[1])]
    result["strength"] = float(strength)
    result["sources"] = [list(t) for t in srcs]
    result["success"] = bool(result["phase"] == "done" and result["error_cm"] <= SUCCESS_CM
                             and result["collisions"] == 0)
    result["wall_s"] = time.perf_counter() - wall0
    result["seed"] = seed
    return result


def _tracking_error(errors: list[float]) -> dict[str, Any]:
    """Median, 95th percentile and largest distance (cm) between the tracked and the true
    position over the frames whose capture time is the truth's time."""
    if not errors:
        return {"n": 0, "median": None, "p95": None, "max": None}
    a = np.asarray(errors)
    return {"n": int(a.size), "median": float(np.median(a)),
            "p95": float(np.percentile(a, 95)), "max": float(a.max())}


def _run_lockstep(sim: LockstepClient, station: Any, clock: VirtualClock,
                  log: Any, frame_every: int, *, jpeg_frames: bool = False,
                  camera: bool = True, spare: bool = False) -> dict[str, Any]:
    """The lockstep loop. The ground station's link is the same
    :class:`~groundstation.mission.ground.LinkSide` (and link manager) as in real time, over an
    in-memory pair: each step the car's radio bytes are written into the pair's car end, the
    link is polled at the step's time, and whatever the link wrote (the command, and the
    heartbeats and Hellos the link manager sends by itself) goes back to the car with the next
    step. The car's true clearance is computed once at the end over every step's true
    position (one vectorized call instead of one per step)."""
    from groundstation.geometry import Pose
    from groundstation.planning.arena import clearance_at
    from protocol.transports import open_transport

    ex = station.executive
    tracker = station.tracker
    worker = station.worker
    truth_pts: list[tuple[float, float]] = []
    track_err: list[float] = []
    waited = 0.0            # wall s the loop waited for the planning worker
    collisions = 0
    tx = b""
    k = 0
    t_prev = 0
    lost_frames = 0
    frames = FrameStats(log)
    url = f"memory://lockstep-{id(station):x}-{next(_LOCKSTEP_IDS)}"
    car_end = open_transport(url, role="car")
    link = LinkSide(ex, url, clock, log=log)
    lm = link.link
    assert lm is not None
    loop0 = time.perf_counter()
    try:
        if camera and not jpeg_frames:
            sim.map_frames()            # raw frames through a shared file, not the pipe
        tx = car_end.read(0.0)          # the link's first Hello
        stopping = 0
        while True:
            k += 1
            t_next = round(k * 1000 / STEPS_PER_S)
            want_frame = (k % frame_every) == 0
            # view: the tracker is done with the frame before the next step
            st = sim.step(t_next - t_prev, tx, frame=want_frame and camera, truth=True,
                          raw=not jpeg_frames, view=True)
            t_prev = t_next
            now = st.t_ms / 1000.0
            if now > clock.monotonic():
                clock.jump_to(now)
            tr = st.truth
            if tr is not None:
                truth_pts.append((float(tr["x"]), float(tr["y"])))
                collisions = int(tr["collisions"])
                if not camera:      # the speed baseline: the true pose, nothing tracked
                    ex.on_pose(Pose(t=now, x=float(tr["x"]), y=float(tr["y"]),
                                    theta=math.radians(float(tr["theta_deg"]))))
            img = st.image()
            if img is not None:
                # the camera's stamp (capture time) when it sends one
                t_cap = now if st.frame_t_ms is None else st.frame_t_ms / 1000.0
                ex.pose_latency = frames.arrived(now, t_cap, st.frame_n)
                res = tracker.process(img, t_cap)
                if log is not None:
                    log.log_track(res)      # /tracker/frame, and /pose if any
                if res.pose is not None:
                    p = res.pose
                    ex.on_pose(p)
                    if tr is not None and st.frame_t_ms in (None, st.t_ms):
                        track_err.append(math.hypot(p.x - float(tr["x"]),
                                                    p.y - float(tr["y"])))
                else:
                    lost_frames += 1
            if st.radio:
                car_end.write(st.radio)
            link.poll(0.0)
            if ex.finished:
                stopping += 1
                link.command(0.0, 0.0)
                tx = car_end.read(0.0)
                if stopping > STEPS_PER_S // 2:
                    break
                continue
            # The jobs the last tick submitted ran meanwhile (beside this step's emulator
            # work, tracking and link): nothing before the tick reads their results, so
            # waiting here, not right after the tick, changes nothing but the wall time.
            w0 = time.perf_counter()
            if spare and ex.phase in (Phase.DECIDE, Phase.PLAN) and \
                    not worker.wait_idle(timeout=0.0):
                # the first wait for a decision or a plan: the emulator and this thread are
                # idle, the next mission's emulator imports meanwhile
                spare = False
                start_spare()
            worker.wait_idle()
            waited += time.perf_counter() - w0
            kc, vc = ex.tick(now, link_ok=link.healthy)
            ex.record.commands += 1
            link.command(kc, vc)
            tx = car_end.read(0.0)
        final = sim.quit()
        loop_s = time.perf_counter() - loop0
        collisions = int(final.get("collisions", collisions))
        s = ex.summary()
        stats = worker.call(StatsJob())
        assert isinstance(stats, StatsResult)
        hj_solves = stats.hj_solves
        snap = lm.snapshot()
    finally:
        link.close()
        car_end.close()
        station.close()
    min_clear = (float(clearance_at(station.arena, np.asarray(truth_pts)).min())
                 if truth_pts else math.inf)
    s.update({
        "collisions": collisions,
        "min_clearance_cm": float(min_clear) if math.isfinite(min_clear) else None,
        "travel_cm": polyline_length(truth_pts),
        "travel_cm_tracked": s["travel_cm"],
        "frames_rx": snap.frames,
        "frames_by_type": dict(snap.counts_by_type),
        "tracker_lost_frames": lost_frames,
        "camera": frames.summary(),
        "tracking_error_cm": _tracking_error(track_err),
        "virtual_s": t_prev / 1000.0,
        "wall_lockstep_s": loop_s,          # the loop, from the first step to QUIT
        "wall_planning_wait_s": waited,     # of which waiting for the planning worker
        "emulator_spare": sim.spare,        # the emulator was a spare (imports done before)
        "hj_solves": hj_solves,
    })
    return s
