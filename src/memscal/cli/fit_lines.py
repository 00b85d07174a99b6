"""What a command prints after an estimator ran: its timing (reference outages, the IMU
clocks), the MEMS time offset and the fit's verdict. Shared by calibrate and ekf (compare
prints the verdicts in its table).

Public names: fit_lines.
"""

from __future__ import annotations

import numpy as np

from memscal.quality import summary_lines


def fit_lines(report: dict) -> list[str]:
    """Lines from a result's report (its "timing", "time_offset" and "quality" blocks)."""
    out = []
    t = report.get("timing") or {}
    if t.get("reference_outages_s"):
        left = t.get("keyframes_without_reference", t.get("epochs_without_reference"))
        out.append(f"reference outages: {len(t['reference_outages_s'])} "
                   f"({t['reference_outage_seconds']:.1f} s); {left} epochs without reference "
                   "observations, none bridging an outage")
    for c in (t.get("clocks") or {}).values():
        if c["regularized"]:
            out.append(f"{c['stream']} {c['note']}")
    to = report.get("time_offset") or {}
    if to.get("estimated"):
        declared = "none" if to["declared_s"] is None else f"{to['declared_s'] * 1e3:+.3f} ms"
        out.append(f"MEMS time offset to the reference: declared {declared}, estimated on top "
                   f"{to['estimated_s'] * 1e3:+.4f} ± {to['sigma_s'] * 1e3:.4f} ms")
    mt = report.get("mounting") or {}
    if mt.get("estimated"):
        r, sg, dec = (np.asarray(mt[k]) for k in ("rpy_deg", "sigma_deg", "declared_rpy_deg"))
        out.append(f"mounting (MEMS -> reference body), roll/pitch/yaw deg: "
                   f"{np.array2string(r, precision=4)} +- {np.array2string(sg, precision=4)} "
                   f"about the MEMS axes (declared {np.array2string(dec, precision=2)}, "
                   f"{mt['change_from_declared_deg']:.3f} deg from it); the matrices exclude it")
    la = report.get("lever_arm") or {}
    if la.get("estimated"):
        out.append(f"lever arm (MEMS from the reference point, reference body axes), m: "
                   f"{np.array2string(np.asarray(la['lever_arm_m']), precision=4)} +- "
                   f"{np.array2string(np.asarray(la['sigma_m']), precision=4)} (declared "
                   f"{np.array2string(np.asarray(la['declared_m']), precision=3)}, "
                   f"{len(la['rounds'])} fits)")
    if "quality" in report:
        out += summary_lines(report["quality"])
    return out
