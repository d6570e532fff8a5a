"""``calibrate show``: a plot like the paper's Fig. 3 (matplotlib, Agg backend, no display)."""

from __future__ import annotations

import io
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from calibration.atomic import write_bytes_atomic
from calibration.model import Calibration
from calibration.samples import Samples


def plot_calibration(
    cal: Calibration, out: str | Path, samples: Samples | None = None, dpi: int = 120
) -> None:
    """Samples (or the patch means with +/- one std), the fitted curve, the curve +/- sigma
    band, and a vertical line at the working range's end; written atomically as PNG."""
    fig, ax = plt.subplots(figsize=(7.0, 4.5), dpi=dpi)
    try:
        if samples is not None:
            ax.plot(samples.gray, samples.adc, ".", ms=2, color="0.55", alpha=0.5,
                    label=f"samples ({len(samples)})")
        if cal.patches:
            ax.errorbar([p.gray for p in cal.patches], [p.mean_adc for p in cal.patches],
                        yerr=[p.std_adc for p in cal.patches], fmt="o", ms=3.5, color="k",
                        capsize=2, lw=0.8, label="patch mean +/- std")
        g = np.linspace(cal.knots_gray[0], cal.knots_gray[-1], 600)
        f = cal.adc_from_gray(g)
        ax.fill_between(g, f - cal.sigma_adc, f + cal.sigma_adc, color="tab:blue", alpha=0.2,
                        label=f"curve +/- sigma ({cal.sigma_adc:.1f} ADC)")
        ax.plot(g, f, "-", color="tab:blue", lw=1.6, label="fitted curve")
        ax.axvline(cal.range_max_gray, color="tab:red", ls="--", lw=1.2,
                   label=f"working range end (gray {cal.range_max_gray:.1f})")
        if cal.range_min_gray > cal.knots_gray[0]:
            ax.axvline(cal.range_min_gray, color="tab:red", ls=":", lw=1.2,
                       label=f"working range start (gray {cal.range_min_gray:.1f})")
        ax.set_xlim(0, 255)
        ax.set_xlabel("gray level (0 black .. 255 white)")
        ax.set_ylabel("sensor ADC (counts)")
        ax.set_title(f"Floor sensor calibration, car {cal.car_id}"
                     + (f", {cal.date}" if cal.date else ""), fontsize=10)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="best")
        fig.tight_layout()
        buf = io.BytesIO()
        fig.savefig(buf, format="png")
    finally:
        plt.close(fig)
    write_bytes_atomic(out, buf.getvalue())
