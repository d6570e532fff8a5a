"""The whole emulated car, once with the C firmware and once with the Python firmware: the
same World (vehicle, floor sensor, radio with loss and corruption both ways, a restart, a
signed link) driven by the same ground station for 12 s of virtual time gives the same radio
bytes and the same true poses, to the last bit."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from firmware_sim.faults import FaultProfile, LinkFaultParams, Restart
from firmware_sim.world import World, WorldSettings, make_world
from protocol.codec import Encoder, StreamDecoder
from protocol.messages import Command, Estop, Hello
from tests.firmware_sim.conftest import ARENA

KEY = bytes(range(100, 132))


def _run(floor: Path, impl: str) -> tuple[list[bytes], list[Any], list[dict[str, Any]]]:
    link = LinkFaultParams(loss=0.05, corrupt=0.05, delay_ms=8.0, jitter_ms=6.0)
    w: World = make_world(ARENA, floor, (70.0, 25.0, 90.0), WorldSettings(
        seed=11, key=KEY, camera=False, firmware_impl=impl,
        faults=FaultProfile(up=link, down=link, restarts=(Restart(8.0, 0.4),))))
    dec = StreamDecoder(KEY, follow_hello=True)
    enc = Encoder(KEY, timestamp_base_ms=1_800_000_000_000)
    radio: list[bytes] = []
    poses: list[Any] = []
    cid = 0
    for step in range(600):                      # 20 ms steps
        t = w.t_ms
        out = b""
        if step % 50 == 0:
            out += enc.encode(Hello(2, 0, 0), t)
        elif dec.peer_boot_id is not None and step % 10 == 0:
            cid += 1 if step % 40 else 0          # keep-alives between new ids
            k = 0.05 if (step // 100) % 2 else -0.04
            out += enc.encode(Command(77, cid, k, 9.0), t)
        if step == 220:
            out += enc.encode(Estop(99, 1), t)    # another terminal stops the car ...
        if step == 270:
            out += enc.encode(Estop(77, 0), t)    # ... and the owner releases it
        w.send_to_car(out)
        w.step(20)
        data = w.read_from_car()
        radio.append(data)
        for fr in dec.feed(data, w.t_ms):
            if isinstance(fr.msg, Hello):
                enc.boot_id = fr.msg.boot_id
        poses.append(w.vehicle.pose)
    w.close()
    kinds = [r for r in w.truth_records if r["type"] in ("command", "mode", "refused", "boot")]
    return radio, poses, kinds


def test_world_with_c_firmware_equals_world_with_python_firmware(floor_toml: Path) -> None:
    rc, pc, kc = _run(floor_toml, "c")
    rp, pp, kp = _run(floor_toml, "python")
    assert sum(map(len, rc)) > 6_000
    assert rc == rp
    assert pc == pp
    assert kc == kp
    modes = [r["mode"] for r in kc if r["type"] == "mode"]
    assert {"DRIVING", "ESTOP", "IDLE"} <= set(modes)
    assert len([r for r in kc if r["type"] == "boot"]) == 2
    assert abs(pc[-1][1] - pc[0][1]) + abs(pc[-1][0] - pc[0][0]) > 20.0   # it drove
