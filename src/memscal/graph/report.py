"""The calibration report plot (PNG): how the estimates settled while the log streamed in
(with 3-sigma bands and the truth where known), the smoothed drift series, the observability
of each coefficient, and the free-inertial proof dS(t).

Public names: plot_calibration.
"""

from __future__ import annotations

import os

import numpy as np

from memscal.coefficients import CoefficientSet
from memscal.graph import factors as fx
from memscal.io.records import CalibrationLog
from memscal.nav.free_inertial import free_inertial
from memscal.units import DEG_H, MG


def _truth_vector(truth: CoefficientSet) -> np.ndarray:
    return np.concatenate([truth.gyro.bias, truth.accel.bias, truth.gyro.matrix.ravel(),
                           truth.accel.matrix.ravel()])


def plot_calibration(result, log: CalibrationLog, out: str | os.PathLike,
                     truth: CoefficientSet | None = None,
                     factory: CoefficientSet | None = None) -> dict:
    """Write the report plot; returns the dS summaries it computed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(2, 3, figsize=(17, 9))
    t = np.array([p.time_s for p in result.partials])
    c = np.array([p.calibration for p in result.partials])
    s = np.array([p.sigma for p in result.partials])
    tv = None if truth is None else _truth_vector(truth)
    for col, (sl, scale, unit, title) in enumerate([
            (fx.SL_BG, DEG_H, "deg/h", "gyro bias while streaming"),
            (fx.SL_BA, MG, "mg", "accelerometer bias while streaming")]):
        a = ax[0, col]
        for i, j in enumerate(range(sl.start, sl.stop)):
            color = f"C{i}"
            a.plot(t / 60, c[:, j] / scale, color=color, label="xyz"[i])
            a.fill_between(t / 60, (c[:, j] - 3 * s[:, j]) / scale,
                           (c[:, j] + 3 * s[:, j]) / scale, color=color, alpha=0.15)
            a.axhline(result.calibration[j] / scale, color=color, ls=":", lw=1)
            if tv is not None:
                a.axhline(tv[j] / scale, color=color, ls="--", lw=1)
        a.set_title(title + ("\n(dotted: final, dashed: truth)" if tv is not None
                             else "\n(dotted: final)"), fontsize=9)
        a.set_xlabel("log time, min")
        a.set_ylabel(unit)
        a.legend(fontsize=8)
        a.grid(alpha=0.3)
    # observability
    a = ax[0, 2]
    ratio = result.sigma / result.prior_sigma
    a.barh(range(fx.CAL_DIM), ratio, color=["C3" if r > 0.5 else "C0" for r in ratio])
    a.set_yticks(range(fx.CAL_DIM))
    a.set_yticklabels(fx.CAL_NAMES, fontsize=6)
    a.set_xscale("log")
    a.axvline(0.5, color="k", lw=0.8, ls=":")
    a.set_title("observability: posterior / prior sigma (red: poorly determined)", fontsize=9)
    a.invert_yaxis()
    # drift series
    tk = 0.5 * (result.keyframe_time_s[1:] + result.keyframe_time_s[:-1])
    for col, (sl, scale, unit, title) in enumerate([
            (slice(3, 6), DEG_H, "deg/h", "smoothed gyro Gauss-Markov drift"),
            (slice(0, 3), MG, "mg", "smoothed accelerometer Gauss-Markov drift")]):
        a = ax[1, col]
        for i, j in enumerate(range(sl.start, sl.stop)):
            a.plot(tk / 60, result.drift[:, j] / scale, lw=0.8, label="xyz"[i])
        a.set_title(title, fontsize=9)
        a.set_xlabel("log time, min")
        a.set_ylabel(unit)
        a.legend(fontsize=8)
        a.grid(alpha=0.3)
    # dS
    a = ax[1, 2]
    runs = [("as logged", None), ("smoother", result.coefficients)]
    if factory is not None:
        runs.insert(1, ("factory", factory))
    if truth is not None:
        runs.append(("truth (systematic)", truth))
    summary = {}
    from memscal.gnss_reference import reference_kind, with_gnss_reference

    if reference_kind(log) != "ins":
        log = with_gnss_reference(log)        # aligned once for every run
    for label, coeffs in runs:
        fi = free_inertial(log, coeffs)
        step = max(1, fi.time_s.size // 3000)
        a.plot((fi.time_s[::step] - fi.start_s) / 60, fi.ds_m[::step] / 1e3, label=label)
        summary[label] = fi.summary()
    a.set_yscale("log")
    a.set_title("free-inertial circular error dS from the end of the stationary part",
                fontsize=9)
    a.set_xlabel("min")
    a.set_ylabel("dS, km")
    a.legend(fontsize=8)
    a.grid(alpha=0.3, which="both")
    fig.suptitle(f"memscal calibrate: unit {log.metadata.unit_serial} "
                 f"({log.metadata.imu_model})")
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return summary
