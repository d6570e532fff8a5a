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

__all__ = ["draw_team", "read_metadata", "replay"]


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


def _ground_station(md: dict[str, str]) -> tuple[Any, Any, tuple[float, float]]:
    """The arena, the signal model (calibration and print map) and the sensor's offset from
    the tag (cm), as the mission used them, from a log's metadata."""
    from calibration import load_calibration
    from calibration.floormap import FloorMap
    from calibration.model import SignalModel
    from groundstation.planning.arena import load_arena
    from groundstation.vision.testbed import load_testbed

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
    return arena, SignalModel(cal, fmap), offset


def replay(log: str | Path, *, algorithm: str | None = None, report: Reporter | None = None,
           say: Callable[[str], None] = print,
           team_figure: str | Path | None = None) -> dict[str, Any]:
    """Replay the log at ``log`` (see the module docstring); ``report`` draws the figures.
    A team's log (``groundstation sim --cars N --log``, ``demo --cars N``: metadata
    ``team_starts``) is replayed by :func:`_replay_team` (the Bayesian mode shared by the
    team; ``algorithm`` is ignored), which also draws every car's track into
    ``team_figure`` when given."""
    from groundstation.io.log import read_log
    from groundstation.mission.ground import LinkSide
    from groundstation.mission.station import MissionSettings, discovery_problem
    from groundstation.planning.discovery import make_strategy
    from groundstation.planning.planner import HJPlanner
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
    if "team_starts" in md:
        return _replay_team(log, md, report=report, say=say, team_figure=team_figure)
    alg = algorithm or md.get("algorithm", "bayes")
    contents = read_log(log, topics=["/link/rx", "/tracker/pose", "/mission/stop",
                                     "/mission/target", "/mission/samples",
                                     "/mission/reject"])
    settings = MissionSettings(algorithm=alg)
    arena, model, offset = _ground_station(md)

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


def _replay_team(log: str | Path, md: dict[str, str], *, report: Reporter | None,
                 say: Callable[[str], None], team_figure: str | Path | None
                 ) -> dict[str, Any]:
    """Replay a team's log: car ``k`` (ids 1..N, as in the log's ``/car<k>/...`` channels)
    is the team strategy's car ``k - 1``. Every car's calibrated sample batches
    (``/car<k>/mission/samples``), stops (``/car<k>/mission/stop``, as the live dwell
    averaged them) and handed-back targets (``/car<k>/mission/reject``) go to one shared
    :class:`~groundstation.planning.discovery.team.TeamBayes` in the order the log recorded
    them (the order the team's worker got them, to within one record); the decisions after
    each stop are printed beside the logged ones. The summary has ``per_car`` (poses,
    frames, samples, stops, travel, decisions) and the team's logged ``/team/summary`` as
    ``logged``; ``report`` gets one record of the whole team (the tracks one after the other,
    apart), ``team_figure`` every car's track in its own colour."""
    from groundstation.io.log import read_log
    from groundstation.mission.station import MissionSettings, discovery_problem
    from groundstation.planning.discovery import BayesSettings
    from groundstation.planning.discovery.team import TeamBayes, TeamSettings
    from groundstation.planning.planner import HJPlanner

    try:
        starts = [(float(st[0]), float(st[1]), float(st[2]))
                  for st in json.loads(md["team_starts"])]
    except (ValueError, TypeError, IndexError, KeyError):
        raise InputError(f"{log}: metadata team_starts is not a list of X,Y,THETA_DEG "
                         "starts") from None
    n = len(starts)
    if not 1 <= n <= 64:
        raise InputError(f"{log}: metadata team_starts has {n} cars (1..64)")
    ids = list(range(1, n + 1))
    kinds = ("tracker/pose", "link/rx", "mission/stop", "mission/target", "mission/samples",
             "mission/reject")
    contents = read_log(log, topics=[f"/car{i}/{k}" for i in ids for k in kinds]
                        + ["/team/summary"])
    arena, model, _offset = _ground_station(md)
    settings = MissionSettings(algorithm="bayes")
    planner = HJPlanner(arena, settings.planner)
    start0 = (starts[0][0], starts[0][1], math.radians(starts[0][2]))
    planner.home = (start0[0], start0[1])
    problem = discovery_problem(arena, settings, model, planner, start0)
    strat = TeamBayes(problem, BayesSettings(), TeamSettings(cars=n))
    records = [MissionRecord() for _ in ids]
    poses = [PoseHistory(keep_s=1e9) for _ in ids]
    events: list[tuple[int, int, int, str, dict[str, Any]]] = []   # log time, seq, car, kind
    for k, cid in enumerate(ids):
        for r in contents.topic(f"/car{cid}/tracker/pose"):
            d = r.data
            p = Pose(x=float(d["x"]), y=float(d["y"]), theta=float(d["theta"]), t=float(d["t"]))
            poses[k].add(p)
            records[k].path.append((p.t, p.x, p.y, p.theta))
        for kind in ("mission/samples", "mission/stop", "mission/reject"):
            for r in contents.topic(f"/car{cid}/{kind}"):
                events.append((int(r.log_time_ns), len(events), k, kind, r.data))
        for r in contents.topic(f"/car{cid}/mission/target"):
            records[k].targets.append((float(r.data["x"]), float(r.data["y"])))
    events.sort()
    for k, (x, y, th) in enumerate(starts):
        strat.for_car(k)
        strat.first_target((x, y, math.radians(th)))
    strat.estimate()
    per_car: list[dict[str, Any]] = [
        {"car": cid, "poses": len(records[k].path), "samples": 0, "stops": 0,
         "frames": len(contents.topic(f"/car{cid}/link/rx")), "decisions": [],
         "logged_decisions": []} for k, cid in enumerate(ids)]
    say(f"replay of {log}: a team of {n} cars, "
        + ", ".join(f"car {c['car']}: {c['poses']} poses" for c in per_car)
        + f"; {sum(1 for e in events if e[3] == 'mission/stop')} stops")
    if not contents.complete:
        say(f"replay: the log is incomplete: {contents.describe()}")
    team_stops = 0
    for _t, _seq, k, kind, d in events:
        strat.for_car(k)
        rec = records[k]
        if kind == "mission/samples":
            rows = list(zip(d["ts"], d["x"], d["y"], d["u"], d["sigma"], d["saturated"],
                            strict=True))
            for t, x, y, u, sg, sa in rows:
                strat.observe_sample(float(x), float(y), float(u), float(sg), bool(sa),
                                     float(t))
                rec.samples.append((float(t), float(x), float(y), float(u), float(sg),
                                    bool(sa)))
            per_car[k]["samples"] += len(rows)
        elif kind == "mission/reject":
            strat.reject_target((float(d["x"]), float(d["y"])), str(d["why"]),
                                bool(d.get("repeat", False)))
        elif all(key in d for key in ("x", "y", "u", "sigma", "n", "saturated", "t1")):
            ps = poses[k].at(float(d["t1"]))
            if ps is not None:
                strat.observe_pose((ps.x, ps.y, ps.theta))
            dec = strat.observe_stop(float(d["x"]), float(d["y"]), float(d["u"]),
                                     float(d["sigma"]), float(d["saturated"]) >= 0.5,
                                     int(d["n"]))
            strat.estimate()
            team_stops += 1
            what = "done" if dec.done else ("target" if dec.target is not None
                                            else "maneuver")
            per_car[k]["stops"] += 1
            per_car[k]["decisions"].append(what)
            per_car[k]["logged_decisions"].append(d.get("decision"))
            rec.stops.append(StopRecord(team_stops, float(d["t1"]), float(d["x"]),
                                        float(d["y"]), float(d["u"]), float(d["sigma"]),
                                        int(d["n"]), float(d["saturated"]),
                                        float(d.get("adc") or math.nan), what, dec.target))
            say(f"car {ids[k]} stop {per_car[k]['stops']} at ({float(d['x']):.1f}, "
                f"{float(d['y']):.1f}): u = {float(d['u']):.4g}: replayed {what}"
                + (f" ({dec.target[0]:.1f}, {dec.target[1]:.1f})" if dec.target is not None
                   else "") + f"; logged {d.get('decision')}")
    est = strat.estimate()
    for k, c in enumerate(per_car):
        pa = np.asarray(records[k].path)
        c["travel_cm"] = (float(np.sum(np.hypot(np.diff(pa[:, 1]), np.diff(pa[:, 2]))))
                          if len(pa) > 1 else 0.0)
    logged = [r.data for r in contents.topic("/team/summary")]
    summary: dict[str, Any] = {
        "log": str(log), "algorithm": "bayes", "logged_algorithm": md.get("algorithm"),
        "cars": n, "estimate": [float(est.position[0]), float(est.position[1])],
        "strength_estimate": float(est.strength), "region_area_cm2": float(est.region_area),
        "stops": team_stops, "stops_per_car": [c["stops"] for c in per_car],
        "samples_used": int(est.samples_used),
        "travel_cm": float(sum(c["travel_cm"] for c in per_car)), "per_car": per_car,
        "decisions": [w for c in per_car for w in c["decisions"]],
        "frames": sum(c["frames"] for c in per_car),
        "logged": logged[-1] if logged else None,
        "log_complete": contents.complete, "log_records": len(contents.records),
        "log_bytes_read": contents.bytes_read, "log_size": contents.size,
        "log_error": contents.error,
    }
    src = json.loads(md["true_source"]) if "true_source" in md else None
    if src is not None:
        summary["error_cm"] = float(math.hypot(est.position[0] - src[0],
                                               est.position[1] - src[1]))
    team = MissionRecord()
    gap = (math.nan, math.nan, math.nan, math.nan)
    for k, rec in enumerate(records):     # one after the other, a gap (NaN) between cars
        team.path.extend(([gap] if k and team.path else []) + rec.path)
        team.samples.extend(rec.samples)
        team.stops.extend(rec.stops)
        team.targets.extend(rec.targets)
    team.samples.sort()
    team.stops.sort(key=lambda st: st.index)
    if report is not None:
        report(MissionReport(summary=summary, record=team, arena=arena, estimate=est,
                             source=src, h_field=settings.discovery_h))
    if team_figure is not None:
        draw_team(team_figure, arena=arena, records=records, ids=ids, estimate=est,
                  summary=summary, source=src, h_field=settings.discovery_h)
    return summary


def draw_team(path: str | Path, *, arena: Any, records: list[MissionRecord], ids: list[int],
              estimate: Any, summary: dict[str, Any], source: Any = None,
              h_field: float = 1.0) -> Path:
    """Every car's track, targets and stops in its own colour (the live view's) with its id,
    over the shared posterior (log scale), the estimate and the true source when known."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle as CircleP
    from matplotlib.patches import Polygon as PolygonP

    from groundstation.view.hub import car_color

    fig, ax = plt.subplots(figsize=(7.0, 7.0), dpi=110)
    fld = getattr(estimate, "field", None)
    if fld is not None:
        f = np.asarray(fld, dtype=float)
        fmax = float(np.nanmax(f)) if np.nanmax(f) > 0 else 1.0
        ny, nx = f.shape
        ax.imshow(np.log10(np.clip(f / fmax, 1e-6, None)), origin="lower", cmap="viridis",
                  alpha=0.6, zorder=1, extent=(-h_field / 2, (nx - 0.5) * h_field,
                                               -h_field / 2, (ny - 0.5) * h_field))
    for o in arena.obstacles:
        ax.add_patch(PolygonP(np.asarray(o.points), closed=True, fc="0.55", ec="0.2", zorder=2)
                     if hasattr(o, "points") else
                     CircleP(o.center, o.radius, fc="0.55", ec="0.2", zorder=2))
    ax.add_patch(PolygonP(np.array([[0, 0], [arena.width, 0], [arena.width, arena.height],
                                    [0, arena.height]]), closed=True, fill=False, ec="k",
                          zorder=2))
    for cid, rec in zip(ids, records, strict=True):
        col = car_color(cid)
        if rec.path:
            pa = np.asarray(rec.path)
            ax.plot(pa[:, 1], pa[:, 2], color=col, lw=1.6, zorder=4,
                    label=f"car {cid}: {len(rec.stops)} stops")
            ax.annotate(f"car {cid}", (pa[-1, 1], pa[-1, 2]), xytext=(5, 5),
                        textcoords="offset points", color=col, fontsize=9, weight="bold",
                        zorder=9)
        if rec.targets:
            tg = np.asarray(rec.targets)
            ax.scatter(tg[:, 0], tg[:, 1], marker="x", color=col, s=30, zorder=5)
        for st in rec.stops:
            ax.scatter([st.x], [st.y], s=60, facecolors="none", edgecolors=col, lw=1.8,
                       zorder=6)
            ax.annotate(str(st.index), (st.x, st.y), xytext=(4, -10),
                        textcoords="offset points", color=col, fontsize=8, zorder=7)
    est = summary["estimate"]
    ax.scatter([est[0]], [est[1]], marker="D", color="magenta", s=60, zorder=8,
               edgecolors="k", label="estimate")
    if source is not None:
        ax.scatter([source[0]], [source[1]], marker="*", color="lime", s=120, zorder=8,
                   edgecolors="k", label="true source")
    ax.set_xlim(-2, arena.width + 2)
    ax.set_ylim(-2, arena.height + 2)
    ax.set_aspect("equal")
    ax.set_xlabel("x (cm)")
    ax.set_ylabel("y (cm)")
    err = summary.get("error_cm")
    ax.set_title(f"a team of {len(ids)}: {summary['stops']} stops, "
                 f"{summary['travel_cm']:.0f} cm driven"
                 + (f", error {err:.1f} cm" if isinstance(err, float) else ""))
    ax.legend(loc="upper left", fontsize=7, framealpha=0.8)
    fig.tight_layout()
    out = Path(path)
    fig.savefig(out)
    plt.close(fig)
    return out
