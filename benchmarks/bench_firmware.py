"""The C firmware: flash and RAM of the cross-compiled core for each board (from ``size``,
the same build as ``make firmware-cross``), and the host build's speed against the Python
firmware on the same 60 s of virtual time (ratio measured in the same run)."""

from __future__ import annotations

import shutil
import statistics
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Any

import firmware
from firmware_sim.cfirmware import CFirmware
from firmware_sim.firmware import Firmware, FirmwareSettings
from protocol.codec import Encoder
from protocol.messages import Command, Ping

FLAGS = ["-Os", "-std=c99", "-Wall", "-Wextra", "-Werror", "-ffunction-sections",
         "-fdata-sections", "-Wl,--gc-sections"]
TARGETS = (
    ("Cortex-M4 (arm-none-eabi-gcc -mcpu=cortex-m4 -mthumb, newlib-nano)", "arm-none-eabi-gcc",
     ["-mcpu=cortex-m4", "-mthumb", "--specs=nano.specs", "--specs=nosys.specs"],
     "arm-none-eabi-size", (16 * 1024, 2 * 1024)),
    ("ATmega328P (avr-gcc -mmcu=atmega328p)", "avr-gcc", ["-mmcu=atmega328p"], "avr-size",
     (32 * 1024, 2 * 1024)),
)
KEY = bytes(range(32))


def sizes() -> list[str]:
    src = firmware.source_dir()
    files = [str(src / f) for f in firmware.CORE_SOURCES] + [str(src / "stub" / "main.c")]
    out = ["| board | flash (text + data) | RAM (data + bss) | budget flash / RAM |",
           "|---|---|---|---|"]
    with tempfile.TemporaryDirectory() as d:
        for name, cc, arch, size, (fmax, rmax) in TARGETS:
            if shutil.which(cc) is None:
                out.append(f"| {name} | {cc} not installed | | |")
                continue
            elf = str(Path(d) / "fw.elf")
            subprocess.run([cc, *arch, *FLAGS, *files, "-o", elf], check=True)
            r = subprocess.run([size, elf], check=True, capture_output=True, text=True)
            text, data, bss = map(int, r.stdout.splitlines()[1].split()[:3])
            out.append(f"| {name} | {text + data} B ({(text + data) / 1024:.1f} KB) | "
                       f"{data + bss} B | {fmax // 1024} KB / {rmax // 1024} KB |")
    return out


class _Hal:
    def __init__(self) -> None:
        self.t = 0

    def read_adc(self, now_ms: int) -> int:
        return (now_ms * 7) % 1024

    def set_drive(self, speed: float, curvature: float) -> None:
        pass

    def collision_count(self) -> int:
        return 0

    def in_contact(self) -> bool:
        return False

    def battery_mv(self) -> int:
        return 3900


def _drive(impl: Any, signed: bool) -> float:
    """Wall seconds for 60 s of virtual time: commands at 5 Hz, a Ping a second, ticks at
    every deadline (the emulator's pattern)."""
    key = KEY if signed else None
    fw = impl(FirmwareSettings(), _Hal(), 0x1234ABCD, key)
    enc = Encoder(key, timestamp_base_ms=1_700_000_000_000, boot_id=0x1234ABCD)
    frames = [enc.encode(Ping(i, i) if i % 5 == 4 else Command(7, i, 0.01, 10.0), i * 200)
              for i in range(300)]
    t0 = time.perf_counter()
    now = 0
    for i, f in enumerate(frames):
        end = i * 200
        while fw.next_deadline_ms() <= end:
            fw.tick(fw.next_deadline_ms())
        now = end
        fw.receive(f, now)
        fw.take_output()
    return time.perf_counter() - t0


def speed() -> list[str]:
    out = ["| firmware | link | 60 s of virtual time | ratio to Python |", "|---|---|---|---|"]
    for signed in (False, True):
        py = statistics.median(_drive(Firmware, signed) for _ in range(5))
        c = statistics.median(_drive(CFirmware, signed) for _ in range(5))
        link = "signed" if signed else "unsigned"
        out.append(f"| Python (baseline) | {link} | {py * 1000:.1f} ms | 1.00 |")
        out.append(f"| C via ctypes | {link} | {c * 1000:.1f} ms | {c / py:.2f} |")
    return out


def run() -> str:
    lines = ["## C firmware", "",
             "Flash and RAM of the core with signing and a stub HAL (firmware/stub/main.c, "
             "including its two 128-slot UART rings; the stack is not counted: about 970 B on the deepest path on Cortex-M4 by `-fstack-usage`, a command refused while signing), `-Os`, "
             "from `size`:", ""]
    lines += sizes()
    lines += ["", "Host build in the emulator (callbacks through ctypes included), median of 5:",
              ""]
    lines += speed()
    return "\n".join(lines)


if __name__ == "__main__":
    print(run())
