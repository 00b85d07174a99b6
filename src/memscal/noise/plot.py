"""Log-log plot of the Allan deviations of a noise analysis (PNG).

Public names: plot_allan.
"""

from __future__ import annotations

import os

from memscal.noise.model import NoiseModel
from memscal.units import DEG_H, MG


def plot_allan(model: NoiseModel, out: str | os.PathLike, title: str | None = None) -> None:
    """Gyro (deg/h) and accelerometer (mg) Allan deviation per axis with 1-sigma intervals,
    the fitted model (dashed) and the read-offs N (at tau = 1 s) and B (at the minimum)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(12, 5))
    for ax, sensor, scale, unit in ((axes[0], model.gyro, DEG_H, "deg/h"),
                                    (axes[1], model.accel, MG, "mg")):
        for i, (c, f) in enumerate(zip(sensor.curves, sensor.fits, strict=True)):
            color = f"C{i}"
            ax.fill_between(c.tau_s, c.adev_lo / scale, c.adev_hi / scale, color=color,
                            alpha=0.2, lw=0)
            ax.loglog(c.tau_s, c.adev / scale, color=color, lw=1.4,
                      label=f"{'xyz'[i]}: N {f.white_density:.3g}, B "
                            f"{'<' if f.bias_instability_is_bound else ''}"
                            f"{f.bias_instability / scale:.3g} {unit}")
            ax.loglog(c.tau_s, f.model_adev(c.tau_s) / scale, color=color, ls="--", lw=0.9)
            ax.plot([f.bias_instability_tau_s], [f.bias_instability * 0.664 / scale], "v",
                    color=color)
            ax.plot([1.0], [f.white_density / scale], "o", color=color, mfc="none")
        ax.set_xlabel("averaging time tau, s")
        ax.set_ylabel(f"Allan deviation, {unit}")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8, loc="upper right")
    axes[0].set_title("gyro (N in rad/sqrt(s); o: N at 1 s, v: minimum)")
    axes[1].set_title("accelerometer (N in m/s/sqrt(s); dashed: fitted model)")
    fig.suptitle(title or f"Allan deviation, {model.origin}")
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
