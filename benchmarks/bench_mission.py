"""Mission benchmarks: ADC-in to command-out latency over loopback, the ground station's CPU
share during a real-time mission, and the lockstep simulation's speed.

The real-time mission is the end-to-end tests' short paper-like mission (start (45, 55, 0 deg),
Bayesian mode) with ``firmware-sim`` as its own process over Zenoh on 127.0.0.1 and its MJPEG
camera, at real time (speedup 1). The latency is measured inside the ground station from the
moment the link manager has read a frame holding an ADC batch to the moment the command the
control loop computed after it has been written to the transport.
"""

from __future__ import annotations

import math
import os
import tempfile
import time
from pathlib import Path


def _cpu() -> float:
    """CPU time of this process and of its waited-for children (the ground station's planning
    process is waited for when the mission ends; the emulator only after the measurement)."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def run() -> str:
    from groundstation.mission.lockstep import DEFAULT_TESTBED, simulate
    from groundstation.mission.realtime import run_mission
    from groundstation.mission.station import MissionSettings
    from groundstation.sim.emuproc import EmulatorProcess
    from tests.e2e.harness import ARENA, SOURCE, START, emulator_args, prepare

    rows: list[str] = []
    with tempfile.TemporaryDirectory(prefix="bench-mission-") as tmp:
        work = Path(tmp)
        prep = prepare(work)
        truth = work / "truth.jsonl"
        with open(work / "emu.err", "w") as err:
            emu = EmulatorProcess("zenoh", emulator_args(prep, truth, speedup=1.0)).start(
                stderr=err)
            try:
                c0, w0 = _cpu(), time.perf_counter()
                s = run_mission(link_url=emu.ground_link, camera_url=emu.camera_url,
                                arena=ARENA, floor=prep.floor, calibration=prep.cal,
                                testbed=DEFAULT_TESTBED,
                                settings=MissionSettings(algorithm="bayes", max_time=240.0),
                                log_path=work / "m.mcap",
                                start=(START[0], START[1], math.radians(START[2])),
                                say=lambda line: None)
                cpu, wall = _cpu() - c0, time.perf_counter() - w0
            finally:
                emu.stop()
        lat = s["adc_to_command_ms"]
        err_cm = math.hypot(s["estimate"][0] - SOURCE[0], s["estimate"][1] - SOURCE[1])
        rows.append(f"| ADC-in to command-out, p50 (target -) | {lat['p50']:.2f} ms |")
        rows.append(f"| ADC-in to command-out, p99 (target <= 5 ms) | {lat['p99']:.2f} ms |")
        rows.append(f"| ADC packets measured | {lat['n']} |")
        rows.append(f"| ground-station CPU share (of one core; control + camera + planning "
                    f"process) during the mission | "
                    f"{100 * cpu / wall:.0f} % ({cpu:.1f} s CPU in {wall:.1f} s) |")
        rows.append(f"| tracker time per frame, median | {s['track_ms_median']:.2f} ms |")
        rows.append(f"| real-time mission: phase, stops, error | {s['phase']}, {s['stops']}, "
                    f"{err_cm:.2f} cm |")
        w1 = time.perf_counter()
        r = simulate(arena=ARENA, source=SOURCE, start=START, algorithm="bayes",
                     work=work / "sim", cache=work / "cache", say=lambda line: None)
        w = time.perf_counter() - w1
        rows.append(f"| lockstep `sim`: virtual s per wall s | {r['virtual_s'] / w:.2f} "
                    f"({r['virtual_s']:.1f} s mission in {w:.1f} s) |")
    return ("## Mission (ground station end to end)\n\n"
            "Real-time mission against `firmware-sim` over Zenoh on 127.0.0.1 (speedup 1), "
            "then the same mission in lockstep (`groundstation sim`). The machine is shared, "
            "so the latency tail includes scheduling by other processes.\n\n"
            "| quantity | value |\n|---|---|\n" + "\n".join(rows))


if __name__ == "__main__":
    print(run())
