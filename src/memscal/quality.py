"""Whether the data contradict a result's sigmas: the chi-square of each observation family
against its dimension, and a verdict that every result carries (``report["quality"]``).

A result's sigmas are a promise only if its observations scatter as the model says. Per
family (the smoother's factor kinds, the filter's observation types), ``chi2 / dim`` is the
whitened squared residual per dimension at the solution (smoother) or the mean normalized
innovation squared of the accepted updates (filter). Under a true model it is at most 1 (a
family whose residuals absorb estimated states -- the IMU, drift and increment factors --
sits well below 1), so:

- ``fail``: a family above FAIL_CHI2_PER_DIM (its errors are at least 1.7x what the model
  assumes: the sigmas are not to be trusted);
- ``warn``: a family above WARN_CHI2_PER_DIM;
- either only where the family's chi2 is also beyond its chi-square 99.999 % (fail) or
  99.9 % point (warn): a ratio is an effect size, and a family of few dimensions (a
  6-dimensional bias prior, the 24-dimensional calibration prior) passes 1.5 by chance
  alone (in 17 % and 5 % of honest runs) where a family of thousands cannot. From about
  100 dimensions (warn) and 20 (fail) the ratio decides;
- ``warn`` also: a reference family below PESSIMISTIC_CHI2_PER_DIM (the reference
  reports larger errors than it has: sigmas pessimistic; not where the reference model was
  adapted to the residuals); more than GATE_WARN_FRACTION of
  a filter observation type rejected by its gate;
- ``pass`` otherwise.

Reasons name the family, its value and the usual causes. Public names: the thresholds,
assess, clock_warnings, summary_lines.
"""

from __future__ import annotations

import math

#: chi2 per dimension above which a family says the model is wrong (errors >= 1.7x).
FAIL_CHI2_PER_DIM = 3.0
#: chi2 per dimension above which a family is flagged (errors >= 1.2x the model's).
WARN_CHI2_PER_DIM = 1.5
#: chi2 per dimension of a reference family below which its sigmas look pessimistic.
PESSIMISTIC_CHI2_PER_DIM = 0.3
#: Fraction of a filter observation type's scalars rejected by the gate that is flagged.
GATE_WARN_FRACTION = 0.01
#: Reference families with fewer dimensions are not judged pessimistic.
MIN_DIM = 100

REFERENCE_FAMILIES = ("reference_pose", "reference_velocity", "position", "velocity")
#: The Gauss-Markov part of an adapted reference model (memscal.graph.reference_fit): its
#: presence means the reference families' sigmas were fitted to the residuals, so a low
#: chi2/dim there is their white part, not a pessimistic model.
ADAPTED_FAMILY = "reference_error_gm"

_CAUSES = {
    "reference_pose": "the reference's position/attitude errors are larger or less "
                      "correlated than modelled (reported sigmas, correlation times), or a "
                      "time offset or lever arm is wrong",
    "reference_velocity": "the reference's velocity errors are larger or less correlated "
                          "than modelled, or a time offset or lever arm is wrong",
    "position": "the reference's position errors are larger or less correlated than "
                "modelled, or a time offset or lever arm is wrong",
    "velocity": "the reference's velocity errors are larger or less correlated than "
                "modelled, or a time offset or lever arm is wrong",
    "imu": "the MEMS noise or drift model is too optimistic, or the axes/units are wrong",
    "increments": "the MEMS and reference IMUs disagree more than their noise: time "
                  "offset, lever arm, mounting or axis mapping",
    "theta": "the angle increments disagree more than modelled: time offset, mounting, "
             "axis mapping, or the reference attitude's error model",
    "va": "the velocity increments disagree more than modelled: time offset, lever arm, "
          "axis mapping",
    "calibration_prior": "the estimate sits far outside its prior (a wrong factory file, "
                         "or a unit worse than its data sheet)",
    "reference_imu_bias_prior": "the reference IMU's bias is outside its navigation-grade "
                                "prior",
    "drift": "the drift (Gauss-Markov) model is too tight",
    "reference_error_gm": "the reference's adapted Gauss-Markov error model is too tight",
    "standstill": "the car moved while taken as standing",
}


#: Standard normal points of the significance a warning (99.9 %) and a failure (99.999 %)
#: need besides their ratio.
WARN_Z, FAIL_Z = 3.090232, 4.264891


def _chi2_point(dim: int, z: float) -> float:
    """The chi-square point of ``dim`` dimensions at the standard normal point z
    (Wilson-Hilferty)."""
    return dim * (1.0 - 2.0 / (9.0 * dim) + z * math.sqrt(2.0 / (9.0 * dim))) ** 3


def assess(families: dict[str, dict], gating: dict[str, dict] | None = None,
           notes: list[str] | None = None, causes: list[tuple[str, str]] | None = None,
           determined: dict | None = None) -> dict:
    """The quality block. families: {name: {"chi2": float, "dim": int}}; gating (filter):
    {name: {"accepted": n, "rejected": n}}; notes: warnings found elsewhere (clock), each
    making the verdict at least ``warn``; causes: (level "fail" | "warn" | "info", text)
    found by memscal.diagnose, listed first among the reasons ("info" leaves the verdict
    as it is); determined: ``determination``'s count, kept as the block's ``determined``."""
    reasons: list[str] = []
    level = 0
    per_dim = {}
    for name, f in families.items():
        dim = int(f.get("dim", 0))
        if dim <= 0:
            continue
        r = float(f["chi2"]) / dim
        per_dim[name] = r
        cause = _CAUSES.get(name, "")
        chi2 = float(f["chi2"])
        if r > FAIL_CHI2_PER_DIM and dim >= 3 and chi2 > _chi2_point(dim, FAIL_Z):
            level = 2
            reasons.append(f"{name}: chi2/dim {r:.2f} > {FAIL_CHI2_PER_DIM:g} ({cause})")
        elif r > WARN_CHI2_PER_DIM and chi2 > _chi2_point(dim, WARN_Z):
            level = max(level, 1)
            reasons.append(f"{name}: chi2/dim {r:.2f} above what its {dim} dimensions allow "
                           f"({cause})")
        elif (name in REFERENCE_FAMILIES and r < PESSIMISTIC_CHI2_PER_DIM and dim >= MIN_DIM
              and ADAPTED_FAMILY not in families):
            level = max(level, 1)
            reasons.append(f"{name}: chi2/dim {r:.2f} < {PESSIMISTIC_CHI2_PER_DIM:g}: the "
                           "reference's errors are smaller than its sigmas say; the result's "
                           "sigmas are pessimistic")
    for name, g in (gating or {}).items():
        n = g.get("accepted", 0) + g.get("rejected", 0)
        if n and g.get("rejected", 0) / n > GATE_WARN_FRACTION:
            level = max(level, 1)
            reasons.append(f"{name}: the gate rejected {g['rejected']} of {n} scalars "
                           f"({100.0 * g['rejected'] / n:.1f} %)")
    for note in notes or []:
        level = max(level, 1)
        reasons.append(note)
    found = []
    for lvl, text in causes or []:
        level = max(level, {"fail": 2, "warn": 1}.get(lvl, 0))
        found.append(text)
    return {"verdict": ("pass", "warn", "fail")[level], "reasons": found + reasons,
            "likely_causes": found,
            "chi2_per_dim": per_dim, "determined": determined,
            "thresholds": {"fail_chi2_per_dim": FAIL_CHI2_PER_DIM,
                           "warn_chi2_per_dim": WARN_CHI2_PER_DIM,
                           "pessimistic_chi2_per_dim": PESSIMISTIC_CHI2_PER_DIM,
                           "gate_warn_fraction": GATE_WARN_FRACTION,
                           "warn_chi2_quantile": 0.999, "fail_chi2_quantile": 0.99999},
            "explanation": "chi2/dim per observation family at the solution; at most 1 "
                           "under a true model (families that absorb estimated states sit "
                           "below 1). fail: the sigmas are not to be trusted."}


#: A result that leaves more than this fraction of its estimated coefficients at the prior
#: (posterior/prior sigma > POORLY_DETERMINED_RATIO) says so among its reasons. Measured
#: with the gkv10-bench prior: 30 s of driving left 19 of 24 there, 60 s 9, 120 s 10, 600 s
#: 4; 1 h against single-point GNSS positions alone (1.5 m) 19: its 3 gyro biases at
#: 0.05-0.12 of the prior, accelerometer biases at 0.44-0.51, the matrices at 0.55-1.
WEAK_FRACTION = 0.75
POORLY_DETERMINED_RATIO = 0.5


def determination(ratio: dict[str, float]) -> dict:
    """How many of the estimated coefficients (name -> posterior/prior sigma) the log
    determines (ratio <= POORLY_DETERMINED_RATIO); ``weak`` when that is fewer than a
    quarter. The service prefers a unit's results that are not weak for its ``latest``."""
    n = sum(1 for r in ratio.values() if r <= POORLY_DETERMINED_RATIO)
    return {"coefficients": n, "estimated": len(ratio),
            "weak": bool(ratio) and len(ratio) - n > WEAK_FRACTION * len(ratio),
            "ratio_limit": POORLY_DETERMINED_RATIO}


def too_little_determined(ratio: dict[str, float]) -> tuple[str, str] | None:
    """The cause a result names when its estimated coefficients (name -> posterior/prior
    sigma) are mostly the prior: "fail" when the log determines none of them (it is no
    calibration), "info" when it determines fewer than a quarter (the sigmas still hold:
    what is not determined stays at the prior, as honest as the prior); None otherwise.
    Both estimators apply it. The verdict is about whether the data contradict the result,
    not about how much they say: a 1-h drive against single-point fixes that determines the
    biases and leaves the matrices at the factory values passes."""
    d = determination(ratio)
    if not ratio:
        return None
    if d["coefficients"] == 0:
        return ("fail", f"nothing determined: the log determines none of the {len(ratio)} "
                f"estimated coefficients (posterior/prior sigma <= {POORLY_DETERMINED_RATIO:g}"
                "): the result is the prior; too short or too still for a calibration")
    if d["weak"]:
        return ("info", f"little determined: the log determines {d['coefficients']} of the "
                f"{len(ratio)} estimated coefficients (posterior/prior sigma <= "
                f"{POORLY_DETERMINED_RATIO:g}); the rest stays at the prior "
                "(report.observability); in the service such a result does not replace a "
                "unit's latest that determines more")
    return None


def clock_warnings(clocks: dict[str, dict]) -> list[str]:
    """Warnings of the stream clocks (memscal.io.timing reports): stamps that jitter by more
    than 10 us and could not be regularized."""
    return [f"{c['stream']} stamps: {c['note']}" for c in clocks.values()
            if c["note"] and not c["regularized"] and (c["jitter_rms_s"] or 0.0) > 1e-5]


def summary_lines(quality: dict) -> list[str]:
    """Lines for a command's output: the verdict, chi2/dim per family, the reasons."""
    fams = ", ".join(f"{k} {v:.2f}" for k, v in quality["chi2_per_dim"].items())
    out = [f"fit: {quality['verdict'].upper()} (chi2/dim: {fams})"]
    out += [f"  {r}" for r in quality["reasons"]]
    if any(v > FAIL_CHI2_PER_DIM for v in quality["chi2_per_dim"].values()):
        out.append("  the data contradict this model: the sigmas above are NOT reliable")
    elif quality["verdict"] == "fail":
        out.append("  this result must not replace the unit's coefficients (reasons above)")
    return out
