"""``groundstation replay``: re-run the estimator and the planner on a logged mission.

The log carries what is needed to rebuild the ground station (the metadata record
``groundstation``: the arena as the ground station saw it, the floor's print map, the car's
calibration, the testbed, the algorithm), every received frame (``/link/rx``) and every pose
(``/tracker/pose``), and the stops the mission made (``/mission/stop``).

The replay decodes the ADC frames again, places each sample at the interpolated pose, runs the
chosen strategy (the logged one by default, or another) on the samples along the path and on
each logged stop's averaged measurement (recomputed from the samples in the stop's window),
re-extracts the HJ path of every leg from the pose where it started, and redraws the figures.
A replay cannot move the car: the path and the stops are those of the log, the decisions are
the replayed strategy's (printed beside the logged ones).
"""

from __future__ import annotations

import json
import math
import tempfile
import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from groundstation.errors import InputError
from groundstation.geometry import Pose
from groundstation.mission.contracts import MissionReport, Reporter
from groundstation.mission.executive import MissionRecord, StopRecord, sensor_point
from groundstation.mission.timeline import PoseHistory

__all__ = ["read_metadata", "replay"]


def read_metadata(path: str | Path) -> dict[str, str]:
    """The ``groundstation`` metadata record of an MCAP log (also from a truncated file)."""
    from groundstation.io.log import read_metadata as read_md

    return read_md(path, "groundstation")


class _Samples:
    """What :class:`~groundstation.mission.ground.LinkSide` feeds: ``on_adc``."""

    def __init__(self) -> None:
        self.batches: list[tuple[float, tuple[int, ...], float]] = []

    def on_adc(self, t: float, adcs: Any, dt: float) -> None:
        self.batches.append((t, tuple(adcs), dt))


def replay(log: str | Path, *, algorithm: str | None = None, report: Reporter | None = None,
           say: Callable[[str], None] = print) -> dict[str, Any]:
    from calibration import load_calibration
    from calibration.floormap import FloorMap
    from calibration.model import SignalModel
    from groundstation.io.log import read_log
    from groundstation.mission.ground import LinkSide
    from groundstation.mission.station import MissionSettings, discovery_problem
    from groundstation.planning.arena import load_arena
    from groundstation.planning.discovery import make_strategy
    from groundstation.planning.planner import HJPlanner
    from groundstation.vision.testbed import load_testbed
    from protocol.codec import DatagramDecoder, StreamDecoder

    md = read_metadata(log)
    need = ("arena_toml", "floor_toml", "cal_toml")
    missing = [k for k in need if k not in md]
    if missing:
        head = read_log(log, topics=[])
        if not head.complete and head.error and not head.error.startswith("byte 0"):
            raise InputError(f"{log}: the log ends before its mission metadata is whole: "
                             f"{head.error}; nothing to replay")
        raise InputError(f"{log}: the log has no mission metadata ({', '.join(missing)} "
                         "missing); it was not written by groundstation sim/run/demo")
    alg = algorithm or md.get("algorithm", "bayes")
    contents = read_log(log, topics=["/link/rx", "/tracker/pose", "/mission/stop",
                                     "/mission/target", "/mission/samples",
                                     "/mission/reject"])
    settings = MissionSettings(algorithm=alg)
    with tempfile.TemporaryDirectory(prefix="gs-replay-") as tmp:
        arena_p = Path(tmp) / "arena.toml"
        arena_p.write_text(md["arena_toml"])
        cal_p = Path(tmp) / "cal.toml"
        cal_p.write_text(md["cal_toml"])
        arena = load_arena(arena_p)
        cal = load_calibration(cal_p)
        offset = (0.0, 0.0)
        if "testbed_toml" in md:    # the sensor's offset from the tag, as the mission used it
            tb_p = Path(tmp) / "testbed.toml"
            tb_p.write_text(md["testbed_toml"])
            offset = load_testbed(tb_p).car.sensor_offset
    m = tomllib.loads(md["floor_toml"])["map"]
    fmap = FloorMap(kind=str(m["kind"]), u_lo=float(m["u_lo"]), u_hi=float(m["u_hi"]),
                    gray_lo=float(m.get("gray_lo", 0.0)), gray_hi=float(m.get("gray_hi", 255.0)))
    model = SignalModel(cal, fmap)

    # poses and samples, exactly as the live ground station placed them
    poses = PoseHistory(keep_s=1e9)
    record = MissionRecord()
    for r in contents.topic("/tracker/pose"):
        d = r.data
        p = Pose(x=float(d["x"]), y=float(d["y"]), theta=float(d["theta"]), t=float(d["t"]))
        poses.add(p)
        record.path.append((p.t, p.x, p.y, p.theta))
    sink = _Samples()
    side = LinkSide(sink)        # no link: the logged frames are handed in one by one
    import base64

    from protocol.messages import from_dict
    n_frames = 0
    for r in contents.topic("/link/rx"):
        d = r.data
        msg = None
        if d.get("msg") is not None:
            try:
                msg = from_dict(d["msg"])
            except ValueError:
                msg = None
        if msg is None:   # decode the raw bytes again
            raw = base64.b64decode(d["raw_b64"])
            dec = DatagramDecoder() if raw[:1] != b"\x00" else StreamDecoder()
            frames = dec.feed(raw, int(float(d["t"]) * 1000))
            if not frames:
                continue
            msg = frames[0].msg
        side.handle(float(d["t"]), msg)
        n_frames += 1
    samples: list[tuple[float, float, float, float, float, bool, float]] = []
    for t0, adcs, dt in sink.batches:
        us, sig, sat = model.u_from_adc(np.asarray(adcs, dtype=float))
        for i, a in enumerate(adcs):
            ts = t0 + i * dt
            pp = poses.at(ts)
            if pp is None:
                continue
            sx, sy = sensor_point(pp.x, pp.y, pp.theta, offset)
            samples.append((ts, sx, sy, float(us[i]), float(sig[i]), bool(sat[i]),
                            float(a)))
    samples.sort()
    record.samples = [(t, x, y, u, s, b) for t, x, y, u, s, b, _ in samples]
    stops_logged = [r.data for r in contents.topic("/mission/stop")]
    rejects: dict[int, list[dict[str, Any]]] = {}
    for r in contents.topic("/mission/reject"):
        rejects.setdefault(int(r.data.get("stops_before", 0)), []).append(r.data)
    targets_logged = [(float(r.data["x"]), float(r.data["y"]), float(r.data["t"]))
                      for r in contents.topic("/mission/target")]

    # the strategy, re-run
    h = settings.discovery_h
    start_md = json.loads(md.get("start", "null"))
    first = poses.latest if not record.path else Pose(x=record.path[0][1], y=record.path[0][2], theta=record.path[0][3], t=record.path[0][0])
    start = ((float(start_md[0]), float(start_md[1]), math.radians(float(start_md[2])))
             if start_md else ((first.x, first.y, first.theta) if first else
                               (arena.width / 2, arena.height / 2, 0.0)))
    planner = HJPlanner(arena, settings.planner)
    problem = discovery_problem(arena, settings, model, planner, start)
    strat = make_strategy(alg, problem)
    strat.first_target(start)
    strat.estimate()          # the live worker's "first" job answers with the estimate too
    say(f"replay of {log}: {len(record.path)} poses, {n_frames} frames, {len(samples)} "
        f"samples, {len(stops_logged)} stops; algorithm {alg}"
        + ("" if alg == md.get("algorithm") else f" (logged: {md.get('algorithm')})"))
    if not contents.complete:
        say(f"replay: the log is incomplete: {contents.describe()}")
    decisions: list[str] = []

    def stop(k: int, st: dict[str, Any], live: bool) -> None:
        """Replay stop ``k`` (0-based): its measurement as the live dwell averaged it when
        ``live`` and the log has it, else averaged again from the rebuilt samples."""
        t0s, t1s = float(st["t0"]), float(st["t1"])
        inside = [q for q in samples if t0s <= q[0] <= t1s]
        logged = live and all(key in st for key in ("x", "y", "u", "sigma", "n", "saturated"))
        if not inside and not logged:
            return
        adc = float(np.mean([q[6] for q in inside])) if inside else math.nan
        if logged:
            x, y, u, sig_u = float(st["x"]), float(st["y"]), float(st["u"]), float(st["sigma"])
            n, satf = int(st["n"]), float(st["saturated"])
        else:
            arr = np.asarray([(q[1], q[2], q[3], q[4], q[5]) for q in inside])
            n = len(arr)
            x, y, u = float(arr[:, 0].mean()), float(arr[:, 1].mean()), float(arr[:, 2].mean())
            sig_u = float(np.sqrt(np.mean(arr[:, 3] ** 2)) / math.sqrt(n))
            satf = float(arr[:, 4].mean())
        ps = poses.at(t1s)
        if ps is not None:
            strat.observe_pose((ps.x, ps.y, ps.theta))
        decision = strat.observe_stop(x, y, u, sig_u, satf >= 0.5, n)
        # the decisions the live mission handed back after this stop (the no-stall rule), in
        # their order; the last one answered is the decision carried out
        for rj in rejects.get(k + 1, []):
            decision = strat.reject_target((float(rj["x"]), float(rj["y"])), str(rj["why"]),
                                           bool(rj.get("repeat", False)))
        strat.estimate()      # as the live "stop" job does
        kind = "done" if decision.done else ("target" if decision.target is not None
                                             else "maneuver")
        logged_kind = st.get("decision")
        decisions.append(kind)
        record.stops.append(StopRecord(k + 1, t1s, x, y, u, sig_u, n, satf, adc,
                                       kind, decision.target))
        say(f"stop {k + 1} at ({x:.1f}, {y:.1f}): u = {u:.4g}: replayed {kind}"
            + (f" ({decision.target[0]:.1f}, {decision.target[1]:.1f})"
               if decision.target is not None else "")
            + f"; logged {logged_kind}"
            + (f" ({st['target'][0]:.1f}, {st['target'][1]:.1f})" if st.get("target") else ""))

    batches = [r.data for r in contents.topic("/mission/samples")]
    if batches and all("stops_before" in d for d in batches):
        # the samples exactly as the live strategy got them (placed on the poses known then,
        # only while driving or planning), in the same order relative to the stops, batch by
        # batch (its binning follows the batches)
        applied = 0
        for d in batches:
            while applied < min(int(d["stops_before"]), len(stops_logged)):
                stop(applied, stops_logged[applied], True)
                applied += 1
            done = False
            for t, x, y, u, sg, sa in zip(d["ts"], d["x"], d["y"], d["u"], d["sigma"],
                                           d["saturated"], strict=True):
                dd = strat.observe_sample(float(x), float(y), float(u), float(sg), bool(sa),
                                          float(t))
                done = done or (dd is not None and dd.done)
            if done:
                strat.estimate()      # as the live worker did when the rule held mid-leg
        while applied < len(stops_logged):
            stop(applied, stops_logged[applied], True)
            applied += 1
    else:
        # older logs: the samples rebuilt from the frames and the poses, stop by stop
        si = 0
        for k, st in enumerate(stops_logged):
            t0s, t1s = float(st["t0"]), float(st["t1"])
            while si < len(samples) and samples[si][0] < t0s:
                t, x, y, u, sg, b, _ = samples[si]
                strat.observe_sample(x, y, u, sg, b, t)
                si += 1
            while si < len(samples) and samples[si][0] <= t1s:
                si += 1
            stop(k, st, False)
        # the samples after the last stop (the last leg, often ended mid-leg by the stopping
        # rule)
        while si < len(samples):
            t, x, y, u, sg, b, _ = samples[si]
            strat.observe_sample(x, y, u, sg, b, t)
            si += 1
    # the planner, re-run: each logged leg from the pose where it started
    for tx, ty, t in targets_logged:
        pl = poses.at(t, max_gap=1.0)
        if pl is None:
            continue
        record.targets.append((tx, ty))
        plan = planner.extract(planner.prepare((tx, ty)), (pl.x, pl.y, pl.theta))
        if plan is not None:
            record.planned.append(plan.poses)
    est = strat.estimate()
    travel = 0.0
    if len(record.path) > 1:
        pa = np.asarray(record.path)
        travel = float(np.sum(np.hypot(np.diff(pa[:, 1]), np.diff(pa[:, 2]))))
    summary: dict[str, Any] = {
        "log": str(log), "algorithm": alg, "logged_algorithm": md.get("algorithm"),
        "estimate": [float(est.position[0]), float(est.position[1])],
        "strength_estimate": float(est.strength), "region_area_cm2": float(est.region_area),
        "stops": len(record.stops), "samples_used": int(est.samples_used),
        "travel_cm": travel, "decisions": decisions, "frames": n_frames,
        "log_complete": contents.complete,
        "log_records": len(contents.records), "log_bytes_read": contents.bytes_read,
        "log_size": contents.size, "log_error": contents.error,
    }
    src = json.loads(md["true_source"]) if "true_source" in md else None
    if src is not None:
        summary["error_cm"] = float(math.hypot(est.position[0] - src[0],
                                               est.position[1] - src[1]))
    if report is not None:
        report(MissionReport(summary=summary, record=record, arena=arena, estimate=est,
                             source=src, h_field=h))
    return summary
