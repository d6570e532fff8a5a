"""The downward-facing phototransistor (a QRB1134 in the paper) and its ADC.

The true transfer curve is shaped like the paper's Fig. 3: monotone in the floor's gray level,
flat above gray 185 (the sensor cannot tell brighter grays apart), ADC = V x 204.8 with 10 bits.
Gray is averaged under the sensor's small footprint (a disk) before the curve; Gaussian noise
(default sigma 12 ADC) is added, then the reading is quantized and clipped to 0..1023.

The curve stays inside the emulator: the ground station must fit its own by calibration.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from firmware_sim.config import Floor

ADC_PER_VOLT = 204.8
ADC_MAX = 1023


@dataclass(frozen=True)
class SensorParams:
    footprint_radius: float = 0.4   # cm, the disk the phototransistor averages over
    noise_sigma: float = 12.0       # ADC counts
    v_dark: float = 0.45            # V over black (gray 0)
    v_bright: float = 4.25          # V at and above the knee
    knee_gray: float = 185.0        # gray above which the sensor is saturated (flat)
    exponent: float = 1.5           # shape of the curve below the knee (> 1: flattens smoothly)


def true_volts(gray: float | np.ndarray, p: SensorParams = SensorParams()) -> np.ndarray:
    """The true (noise-free) sensor voltage for a gray level 0..255 (array or scalar)."""
    g = np.clip(np.asarray(gray, dtype=np.float64), 0.0, 255.0)
    r = np.clip(1.0 - g / p.knee_gray, 0.0, 1.0)
    return p.v_dark + (p.v_bright - p.v_dark) * (1.0 - r ** p.exponent)


def true_adc(gray: float | np.ndarray, p: SensorParams = SensorParams()) -> np.ndarray:
    """The true ADC (continuous, before noise and quantization) for a gray level."""
    return true_volts(gray, p) * ADC_PER_VOLT


@dataclass(frozen=True)
class Window:
    start_s: float
    end_s: float

    def contains(self, t_s: float) -> bool:
        return self.start_s <= t_s < self.end_s


@dataclass(frozen=True)
class SensorFaults:
    """Stuck windows (the reading freezes at its last value or at ``value``) and random spikes
    (with probability ``spike_prob`` a sample reads ``spike_adc``)."""

    stuck: tuple[tuple[Window, int | None], ...] = ()
    spike_prob: float = 0.0
    spike_adc: int = ADC_MAX


@dataclass
class Reading:
    gray: float        # true gray under the footprint
    adc_true: float    # true curve, before noise
    adc: int           # what the ADC reports
    fault: str | None = None


@dataclass
class FloorSensor:
    floor: Floor
    params: SensorParams = SensorParams()
    faults: SensorFaults = SensorFaults()
    seed: int = 0
    _smooth: np.ndarray = field(init=False, repr=False)
    _rng: np.random.Generator = field(init=False, repr=False)
    _last: int = field(init=False, default=0)
    _stuck_value: int | None = field(init=False, default=None)

    def __post_init__(self) -> None:
        pxx, pxy = self.floor.px_per_cm
        rx = max(0.5, self.params.footprint_radius * pxx)
        ry = max(0.5, self.params.footprint_radius * pxy)
        kx, ky = math.ceil(rx), math.ceil(ry)
        yy, xx = np.mgrid[-ky:ky + 1, -kx:kx + 1]
        kern = ((xx / rx) ** 2 + (yy / ry) ** 2 <= 1.0).astype(np.float32)
        kern /= kern.sum()
        self._smooth = cv2.filter2D(self.floor.gray.astype(np.float32), -1, kern,
                                    borderType=cv2.BORDER_REPLICATE)
        self._rng = np.random.default_rng(self.seed)

    def gray_at(self, x: float, y: float) -> float:
        """Gray averaged under the footprint centred at floor point (x, y) cm (bilinear)."""
        h, w = self._smooth.shape
        fw, fh = self.floor.size
        c = min(max(x * w / fw - 0.5, 0.0), w - 1.0)
        r = min(max((fh - y) * h / fh - 0.5, 0.0), h - 1.0)
        c0, r0 = min(int(c), w - 2), min(int(r), h - 2)
        a, b = c - c0, r - r0
        s = self._smooth
        return float((1 - a) * (1 - b) * s[r0, c0] + a * (1 - b) * s[r0, c0 + 1]
                     + (1 - a) * b * s[r0 + 1, c0] + a * b * s[r0 + 1, c0 + 1])

    def read(self, x: float, y: float, t_s: float) -> Reading:
        """One ADC sample with the sensor at (x, y) cm at time t_s (for fault windows)."""
        g = self.gray_at(x, y)
        ideal = float(true_adc(g, self.params))
        noisy = ideal + self.params.noise_sigma * float(self._rng.standard_normal())
        adc = int(min(ADC_MAX, max(0, round(noisy))))
        fault = None
        stuck = next(((w, v) for w, v in self.faults.stuck if w.contains(t_s)), None)
        if stuck is not None:
            if self._stuck_value is None:
                self._stuck_value = stuck[1] if stuck[1] is not None else self._last
            adc = self._stuck_value
            fault = "stuck"
        else:
            self._stuck_value = None
            if self.faults.spike_prob > 0 and self._rng.random() < self.faults.spike_prob:
                adc = self.faults.spike_adc
                fault = "spike"
        self._last = adc
        return Reading(g, ideal, adc, fault)
