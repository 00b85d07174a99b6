"""The smoother's result: coefficients with sigmas (the shared coefficients schema), the
observability of each coefficient, identified drift models (eq. 6), residual statistics and
solver information.

Public names: CalibrationResult, compare_with_truth, lever_arm_fit.
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np

from memscal import diagnose
from memscal.coefficients import CoefficientSet, GaussMarkov, SensorCoefficients
from memscal.graph import factors as fx
from memscal.graph import groups
from memscal.identification import identify_gauss_markov
from memscal.nav import transform
from memscal.quality import (
    POORLY_DETERMINED_RATIO,
    assess,
    clock_warnings,
    determination,
    too_little_determined,
)
from memscal.units import DEG_H, MG


@dataclass
class CalibrationResult:
    coefficients: CoefficientSet
    calibration: np.ndarray          # (24,) the calibration part of C (factors.CAL_NAMES)
    covariance: np.ndarray           # (24, 24)
    prior_sigma: np.ndarray          # (24,)
    keyframe_time_s: np.ndarray      # (K+1,)
    drift: np.ndarray                # (K, 6) smoothed drift per interval [accel, gyro]
    partials: list                   # PartialEstimate history of the streaming pass
    report: dict

    @property
    def sigma(self) -> np.ndarray:
        return np.sqrt(np.diag(self.covariance))

    @classmethod
    def build(cls, smoother, est, cov, graph, kinds, m, lin, history,
              rb_cov=None) -> CalibrationResult:
        from memscal.graph.smoother import MAX_OUTLIER_FRACTION, OUTLIER_CHI2_PER_DIM

        c = est.atVector(fx.C_KEY)
        prior = smoother.prior
        prior_mean, prior_sigma = prior.mean, prior.marginal_sigma()
        mount_doc, mount_report = None, None
        if getattr(smoother, "mounting_stage", None) is not None:
            c, cov, prior_mean, prior_sigma, mount_doc, mount_report = _split_mounting(
                smoother, c, cov)
        lever = getattr(smoother, "lever_arm", None)
        if lever is not None and lever["estimated"]:
            from memscal.coefficients import Mounting

            mount_doc = mount_doc or Mounting(smoother.meta.mounting_rpy_rad)
            mount_doc.lever_arm_m = np.asarray(lever["lever_arm_m"])
            mount_doc.lever_arm_sigma_m = np.asarray(lever["sigma_m"])
        sig = np.sqrt(np.diag(cov))
        rb = (est.atConstantBias(fx.RB_KEY).vector().tolist() if est.exists(fx.RB_KEY)
              else None)
        rb_sigma = None if rb_cov is None else np.sqrt(np.diag(rb_cov)).tolist()
        drift = lin.drift
        kf_dt = smoother.cfg.keyframe_dt_s
        gm_g = identify_gauss_markov(drift[:, 3:], kf_dt)
        gm_a = identify_gauss_markov(drift[:, :3], kf_dt)
        ratio = sig[:fx.CAL_DIM] / prior_sigma[:fx.CAL_DIM]
        residuals = _residuals(graph, est, kinds)
        meta = smoother.meta
        coeffs = CoefficientSet(
            gyro=SensorCoefficients(bias=c[fx.SL_BG], matrix=c[fx.SL_KG].reshape(3, 3),
                                    bias_sigma=sig[fx.SL_BG],
                                    matrix_sigma=sig[fx.SL_KG].reshape(3, 3),
                                    gauss_markov=gm_g,
                                    noise_density=np.full(3, prior.gyro_noise)),
            accel=SensorCoefficients(bias=c[fx.SL_BA], matrix=c[fx.SL_KA].reshape(3, 3),
                                     bias_sigma=sig[fx.SL_BA],
                                     matrix_sigma=sig[fx.SL_KA].reshape(3, 3),
                                     gauss_markov=gm_a,
                                     noise_density=np.full(3, prior.accel_noise)),
            unit_serial=meta.unit_serial, imu_model=meta.imu_model, source_kind="smoother",
            source_detail="memscal.graph factor-graph smoother (chunked QR elimination + full "
                          "relinearization)",
            mounting=mount_doc)
        cfg = smoother.cfg
        weak = [n for n, r in zip(fx.CAL_NAMES, ratio, strict=True) if r > 0.5]
        report = {
            "model_note": "coefficients describe the errors remaining in the logged MEMS data",
            "prior_source": prior.source,
            "noise_model": {**(getattr(smoother, "noise_report", None) or
                               {"source": "the prior", "identified": None}),
                            "gyro_noise_density_rad_sqrt_s": prior.gyro_noise,
                            "accel_noise_density_m_s_sqrt_s": prior.accel_noise,
                            "from_residuals": getattr(smoother, "noise_model_fit", None)},
            "observability": {
                "posterior_over_prior_sigma": dict(zip(fx.CAL_NAMES, ratio.tolist(),
                                                       strict=True)),
                "poorly_determined": weak,
                "correlated_pairs": groups.correlated_pairs(cov[:fx.CAL_DIM, :fx.CAL_DIM]),
                "correlation_limit": groups.CORRELATION_LIMIT,
                "explanation": "ratio ~1: the drive did not determine the coefficient (the "
                               "result is the prior); << 1: well determined",
            },
            "gauss_markov_used": {
                "gyro": GaussMarkov(A=prior.gm_a_gyro, G=prior.gm_sigma[3:] * np.sqrt(
                    2 * prior.gm_a_gyro), sigma=prior.gm_sigma[3:]).to_json(),
                "accel": GaussMarkov(A=prior.gm_a_accel, G=prior.gm_sigma[:3] * np.sqrt(
                    2 * prior.gm_a_accel), sigma=prior.gm_sigma[:3]).to_json()},
            "gauss_markov_identified": {"method": "eq. 6 on the smoothed per-keyframe drift",
                                        "gyro": gm_g.to_json(), "accel": gm_a.to_json()},
            "residuals": residuals,
            # what the log was calibrated against: a reference INS, or GNSS fixes alone
            # (memscal.gnss_reference: the alignment that gave the starting attitude)
            "reference_kind": meta.extra.get("reference_kind", "ins"),
            "reference_outliers": {
                "rejected": [smoother.rejected[k] for k in sorted(smoother.rejected)],
                "gate_chi2_per_dim": OUTLIER_CHI2_PER_DIM,
                "max_fraction": MAX_OUTLIER_FRACTION,
                "note": "a keyframe whose reference factor's chi2 exceeded the gate (times "
                        "its family's median chi2/dim where above 1) after the first solve "
                        "left the reference factors; the log was solved again without it"},
            "gnss_alignment": meta.extra.get("gnss_alignment"),
            "solver": {
                "keyframes": int(smoother.kf.size), "keyframe_dt_s": kf_dt,
                "chunk_keyframes": cfg.chunk_keyframes, "chunks": len(smoother.partials),
                "final_solver": cfg.final_solver, "outer_iterations": history,
                "factors": len(kinds), "timings_s": dict(smoother.timings),
                "factors_used": {"attitude": cfg.attitude_used(
                                     "rimu_w" in m and cfg.use_increments),
                                 "velocity": cfg.use_velocity,
                                 "position": cfg.use_position,
                                 "increments": cfg.use_increments,
                                 "standstill": cfg.use_standstill,
                                 "vehicle": cfg.vehicle,
                                 "increments_from": "reference IMU" if "rimu_w" in m
                                 else "GNSS fixes" if meta.extra.get("reference_kind")
                                 == "gnss" else "reference attitude and velocity"},
            },
            "reference_imu_bias": {
                "estimate": rb, "sigma": rb_sigma,
                "order": "accel x, y, z (m/s^2), gyro x, y, z (rad/s)",
                "note": "estimated only when the log has reference IMU increments"},
            "standstill": _standstill_report(smoother, graph, est),
            "timing": _timing_report(smoother, m),
            "estimated": {"groups": list(cfg.estimate_groups) if cfg.estimate_groups
                          else list(groups.DEFAULT_GROUPS),
                          "held_at_prior": list(prior.held),
                          "auto_held": getattr(smoother, "auto_held", []),
                          "sigma_before_holding": None if getattr(
                              smoother, "sigma_before_holding", None) is None else dict(zip(
                                  fx.CAL_NAMES, smoother.sigma_before_holding.tolist(),
                                  strict=True)),
                          "note": "held elements keep their prior mean (their sigma is the "
                                  "held prior's, not an estimate); the other sigmas are "
                                  "conditional on those values: an error in a held element "
                                  "goes into the coefficients correlated with it (auto-hold: "
                                  "sigma_before_holding includes it)"},
            "reference_model": getattr(smoother, "reference_model", None),
            "drift_model": getattr(smoother, "drift_model", None),
            "coarse": _json_coarse(getattr(smoother, "coarse", None)),
            "time_offset": _time_offset_report(smoother, c, sig),
            "lever_arm": lever or {"estimated": False,
                                   "lever_arm_m": np.asarray(meta.lever_arm_m).tolist(),
                                   "note": "the log's declared lever arm (reference body "
                                           "axes, m)"},
            "mounting": mount_report or {
                "estimated": False,
                "rpy_deg": np.degrees(meta.mounting_rpy_rad).tolist(),
                "note": "the log's declared mounting; the matrices' antisymmetric parts hold "
                        "any small error of it (calibrate --estimate ...,mounting to "
                        "estimate it)"},
            "vehicle": None if cfg.vehicle is None else {
                "model": cfg.vehicle,
                "nhc_sigma_m_s": cfg.nhc_sigma_m_s * smoother.nhc_scale,
                "nhc_sigma_configured_m_s": cfg.nhc_sigma_m_s,
                "nhc_point_m": list(cfg.nhc_point_m or (0.0, 0.0, 0.0)),
                "note": "non-holonomic constraints (no lateral or vertical velocity of the "
                        "no-slip point, at nhc_point_m from the reference point, vehicle "
                        "axes) at every keyframe, their sigma widened where the residuals "
                        "asked for it (memscal.vehicle)"},
            "covariance": cov[:fx.CAL_DIM, :fx.CAL_DIM].tolist(),
            "covariance_order": list(fx.CAL_NAMES),
        }
        report["diagnostics"] = _diagnostics(smoother, m, c, prior_mean, prior_sigma, est)
        notes = list(report["timing"]["warnings"])
        rm = report["reference_model"] or {}
        if rm.get("adapted") and not rm.get("converged", True):
            notes.append(f"the reference error model did not settle in {len(rm['rounds'])} "
                         "adaptation rounds (report.reference_model.rounds): the data "
                         "determine it weakly, and the sigmas depend on where it stopped")
        report["quality"] = assess(residuals, notes=notes, causes=_causes(report),
                                   determined=determination(_estimated_ratio(report)))
        return cls(coeffs, c[:fx.CAL_DIM], cov[:fx.CAL_DIM, :fx.CAL_DIM],
                   prior_sigma[:fx.CAL_DIM], smoother.kf.time_s,
                   drift, smoother.partials, report)


#: A stretch at rest whose whitened residuals exceed this chi2 per dimension did not stand
#: as still as the standstill model assumes (sway or a slow lean beyond the jitter).
STANDSTILL_CHI2_LIMIT = 3.0


def _standstill_report(smoother, graph, est) -> dict:
    """The stretches at rest the smoother found (keyframes sharing an anchor pose), each
    with the chi2 per dimension of its standstill factors (in ``graph``) at the estimate."""
    cfg = smoother.cfg
    t = smoother.kf.time_s
    members: dict[int, list[int]] = {}
    for k, run in smoother._run_of.items():
        members.setdefault(run, []).append(k)
    stretches = []
    for run, idx in sorted(smoother._standstill_factors.items()):
        ks = members[run]
        chi2 = sum(2.0 * graph.at(i).error(est) for i in idx)
        dim = sum(graph.at(i).dim() for i in idx)
        stretches.append({"start_s": float(t[min(ks)]), "end_s": float(t[max(ks)]),
                          "keyframes": len(ks), "chi2_per_dim": chi2 / dim})
    bad = [s for s in stretches if s["chi2_per_dim"] > STANDSTILL_CHI2_LIMIT]
    return {"used": cfg.use_standstill, "keyframes": len(smoother._run_of),
            "stretches": len(stretches),
            "seconds": float(sum(s["end_s"] - s["start_s"] for s in stretches)),
            "stretches_s": [[s["start_s"], s["end_s"]] for s in stretches],
            "stretch_detail": stretches,
            "chi2_limit": STANDSTILL_CHI2_LIMIT,
            "inconsistent_stretches": [[s["start_s"], s["end_s"]] for s in bad],
            "note": "keyframes at rest share one pose up to a white jitter and have zero "
                    "velocity (SmootherConfig.standstill_*); an inconsistent stretch moved "
                    "more than that: calibrate again without --standstill"}


def lever_arm_fit(meta, m: dict, est=None) -> dict | None:
    """memscal.diagnose.lever_arm_error on a pass's measurements ``m``, with the error and
    its covariance also in reference body axes (``error_reference_axes_m``,
    ``covariance_reference_axes_m2``). Against GNSS alone (the reference attitude a stand-in
    from the alignment, 0.1-1 deg off) the MEMS velocity changes are turned with the
    solution's attitudes ``est`` instead: the stand-in's errors looked like a lever arm
    0.3-0.5 m off."""
    refk, on_ref = m["ref"], np.asarray(m["on_ref"], bool)
    rot = refk.rot_be
    if est is not None and meta.extra.get("reference_kind") == "gnss":
        rot = np.array([est.atPose3(fx.X(k)).rotation().matrix() if est.exists(fx.X(k))
                        else refk.rot_be[k] for k in range(rot.shape[0])])
    lever = diagnose.lever_arm_error(rot, m["dvel"], refk.gravity_e[:-1], m["dt"],
                                     refk.vel_e, m["rate_b"], on_ref[:-1] & on_ref[1:])
    if lever is not None:
        c_mount = transform.euler_to_dcm(*meta.mounting_rpy_rad)
        lever["error_reference_axes_m"] = (c_mount @ np.asarray(
            lever["error_mems_axes_m"])).tolist()
        lever["covariance_reference_axes_m2"] = (
            c_mount @ np.asarray(lever["covariance_m2"]) @ c_mount.T).tolist()
    return lever


def _split_mounting(smoother, c, cov):
    """The estimated mounting out of the matrices (memscal.mounting.split): (c, cov, prior
    mean, prior sigmas) with the matrices relative to the estimated mounting, the document's
    Mounting and the report's entry. smoother.meta's mounting is the coarse stage's (or the
    declared one where the log did not move enough for it)."""
    from memscal import mounting as mt
    from memscal.coefficients import Mounting

    stage, meta, prior = smoother.mounting_stage, smoother.meta, smoother.prior
    lin = np.zeros((fx.C_DIM + 3, fx.C_DIM))
    lin[:fx.CAL_DIM, :fx.CAL_DIM] = mt.split_linear()[:fx.CAL_DIM]
    lin[fx.CAL_DIM:fx.C_DIM, fx.CAL_DIM:] = np.eye(fx.C_DIM - fx.CAL_DIM)
    lin[fx.C_DIM:, :fx.CAL_DIM] = mt.split_direction()
    if "misalignment" in smoother.cfg.estimate_groups:
        r, kg, ka = mt.split(c[fx.SL_KG].reshape(3, 3), c[fx.SL_KA].reshape(3, 3))
    else:
        # bias + mounting: the graph's rotation is linear (C = mean + J delta), so is its
        # inverse; the exact split would leave delta^2 / 2 in the held matrices
        v = lin @ c
        r = mt.exp_rotation(v[fx.C_DIM:])
        kg, ka = v[fx.SL_KG].reshape(3, 3), v[fx.SL_KA].reshape(3, 3)
    full = lin @ cov @ lin.T
    # the prior's shared rotation goes wholly into the mounting (lin @ J = [0; I]): added
    # there, not carried through the matrices, where it would cancel to rounding noise
    pfull = (lin * prior.sigma**2) @ lin.T
    pfull[fx.C_DIM:, fx.C_DIM:] += prior.mount_sigma_rad**2 * np.eye(3)
    c = c.copy()
    c[fx.SL_KG], c[fx.SL_KA] = kg.ravel(), ka.ravel()
    pm = (lin @ prior.mean)[:fx.C_DIM]
    c_total = mt.dcm(meta.mounting_rpy_rad) @ r
    rpy = np.asarray(transform.dcm_to_euler(c_total), float)
    sigma = np.sqrt(np.diag(full[fx.C_DIM:, fx.C_DIM:]))
    coarse = stage["coarse"]
    c_dec = mt.dcm(stage["declared_rpy_rad"])
    undetermined = [axis for axis, s_ in zip("xyz", sigma, strict=True)
                    if s_ > POORLY_DETERMINED_RATIO * prior.mount_sigma_rad]
    report = {
        "estimated": True,
        "rpy_deg": np.degrees(rpy).tolist(), "sigma_deg": np.degrees(sigma).tolist(),
        "undetermined_axes": undetermined,
        "declared_rpy_deg": np.degrees(stage["declared_rpy_rad"]).tolist(),
        "change_from_declared_deg": float(np.degrees(np.linalg.norm(
            mt.rotation_error(c_dec, c_total)))),
        "small_rotation_deg": np.degrees(mt.rotation_error(np.eye(3), r)).tolist(),
        "prior_sigma_deg": float(np.degrees(smoother.prior.mount_sigma_rad)),
        "coarse": None if coarse is None else {
            "rpy_deg": np.degrees(coarse["rpy_rad"]).tolist(),
            "intervals": coarse["intervals"], "spread": coarse["spread"],
            "residual_fraction": coarse["residual_fraction"],
            "scatter_deg": coarse.get("scatter_deg")},
        "note": "rotation MEMS case -> reference body; sigma_deg: the rotation error about "
                "the MEMS axes. The matrices are relative to it: the rotation both triads "
                "share is the mounting, asym(Kg) + asym(Ka) = 0 (docs/coefficients.md)"
                + ("; undetermined_axes (MEMS axes): the sigma is more than half the prior's,"
                   " the data hardly see that rotation" if undetermined else "")
                + ("" if coarse is not None else "; the log did not move enough for the "
                   "coarse stage: linearized about the declared mounting")}
    return (c, full[:fx.C_DIM, :fx.C_DIM], pm, np.sqrt(np.diag(pfull))[:fx.C_DIM],
            Mounting(rpy, sigma, True), report)


def _diagnostics(smoother, m: dict, c: np.ndarray, prior_mean: np.ndarray,
                 prior_sigma: np.ndarray, est=None) -> dict:
    """memscal.diagnose on the final solution: the axis map of the MEMS against the
    reference's rotations, the lever-arm pattern in the velocity residuals, coefficients far
    from their prior."""
    refk, on_ref = m["ref"], np.asarray(m["on_ref"], bool)
    n = refk.rot_be.shape[0]
    both = on_ref[:-1] & on_ref[1:]
    theta_ref = np.array([gtsam.Rot3.Logmap(gtsam.Rot3(refk.rot_be[k].T @ refk.rot_be[k + 1]))
                          for k in range(n - 1)])
    # the raw MEMS rotations (the estimate may have absorbed part of a wrong mapping)
    # against GNSS alone the reference attitude is a stand-in made from the MEMS's own
    # rotations (memscal.gnss_reference): no independent axis map to compare with
    axes = None if smoother.meta.extra.get("reference_kind") == "gnss" else \
        diagnose.axis_mapping(np.asarray(m["theta_raw"])[both], theta_ref[both])
    # the lever-arm pattern lives in the reference velocities: none where they are not
    # observations (GNSS fixes without velocities: the stand-in differences positions)
    lever = lever_arm_fit(smoother.meta, m, est) if smoother.cfg.use_velocity else None
    xc = None
    rimu = smoother._rimu.get()
    if not smoother.cfg.estimate_time_offset and rimu is not None:
        from memscal.capture.alignment import estimate_log_offset
        from memscal.errors import MemscalError

        meta = smoother.meta
        try:
            xc = estimate_log_offset(smoother._mems.get(), meta.mems_rate_hz, rimu,
                                     meta.reference_imu_rate_hz or meta.mems_rate_hz
                                     ).to_dict()
        except MemscalError:
            xc = None
    return {"axis_mapping": axes, "lever_arm": lever, "time_offset_by_correlation": xc,
            "prior_conflicts": diagnose.prior_conflicts(
                c[:fx.CAL_DIM], prior_mean[:fx.CAL_DIM], prior_sigma[:fx.CAL_DIM],
                list(fx.CAL_NAMES))}


def _estimated_ratio(report: dict) -> dict[str, float]:
    """Posterior/prior sigma of the coefficients the run estimated (not held at the prior)."""
    held = set(report["estimated"]["held_at_prior"])
    return {n: r for n, r in report["observability"]["posterior_over_prior_sigma"].items()
            if n not in held}


def _causes(report: dict) -> list[tuple[str, str]]:
    """The likely causes the diagnostics point to, most specific first: a time offset held
    at a wrong value (found by correlating rate magnitudes, which no mounting changes; a lag
    distorts the axis map and mimics a lever arm), the axis mapping, the lever arm, a log
    that determines too little (memscal.quality.too_little_determined), then a prior
    conflict where nothing structural was found."""
    d, out = report["diagnostics"], []
    xc = d.get("time_offset_by_correlation")
    offset_wrong = xc is not None and abs(xc["offset_s"]) > 1e-3
    if offset_wrong:
        out.append(("fail" if abs(xc["offset_s"]) > 5e-3 else "warn",
                    f"time offset: the MEMS and reference IMU rates line up "
                    f"{xc['offset_s'] * 1e3:+.1f} ms apart beyond the declared offset "
                    "(cross-correlation), and the offset is held: declare it in the log or "
                    "let it be estimated"))
    ax = d["axis_mapping"]
    if ax is not None and not ax["consistent"] and not offset_wrong:
        fix = ("fix the axis mapping in the log (a rotation cannot mirror axes)"
               if ax["determinant"] < 0 else "fix the mounting in the log or estimate it "
               "(calibrate --estimate all)")
        out.append(("fail", f"axis mapping or mounting: {diagnose.describe_map(ax['matrix'])}"
                    f" (the MEMS rotations against the reference's, declared mounting "
                    f"applied); {fix}"))
    la = d["lever_arm"]
    if la is not None and la["significant"] and not offset_wrong and not out:
        e = np.asarray(la["error_reference_axes_m"])
        out.append(("fail", "lever arm: the MEMS and reference velocity changes differ by "
                    f"Delta[R (omega x dl)]: the true lever arm looks {np.round(e, 3).tolist()} "
                    f"m (reference body axes, |dl| = {la['norm_m']:.2f} m) from the declared "
                    "one; fix it in the log or estimate it (calibrate --estimate all)"))
    little = too_little_determined(_estimated_ratio(report))
    if little is not None:
        out.append(little)
    pc = d["prior_conflicts"]
    if pc and not out:
        names = ", ".join(f"{p['name']} ({p['prior_sigmas']:+.0f} sigma)" for p in pc[:4])
        out.append(("warn", f"prior conflict: {names} far outside the prior (a wrong "
                    "factory file, or a unit worse than its data sheet)"))
    rm = report.get("reference_model")
    if rm and rm["adapted"]:
        used = rm["used"]
        words = "; ".join(f"{f} x{u['gm_sigma_scale']:.2g} Gauss-Markov (tau {u['tau_s']:.0f} s)"
                          f" + x{u['white_sigma_scale']:.2g} white" for f, u in used.items()
                          if f in (rm["rounds"][-1]["fits"] if rm["rounds"] else {}))
        out.append(("info", f"reference error model adapted to the residuals ({rm['why']}): "
                    f"{words} of the reported sigmas (report.reference_model)"))
    dm = report.get("drift_model")
    if dm and dm["adapted"]:
        u = dm["used"]
        words = []
        for x in dm["search"]:
            if x["triad"] == "accel" and x["used"]:
                words.append(f"accelerometers {u['accel_sigma_m_s2'][0] / MG:.3g} mg, tau "
                             f"{u['accel_tau_s'][0]:.0f} s")
            elif x["triad"] == "gyro" and x["used"]:
                words.append(f"gyros {u['gyro_sigma_rad_s'][0] / DEG_H:.3g} deg/h, tau "
                             f"{u['gyro_tau_s'][0]:.0f} s")
        out.append(("info", "MEMS drift model fitted to the log, the prior having none: "
                    f"Gauss-Markov {'; '.join(words)} (report.drift_model)"))
    to = report["time_offset"]
    found = to["total_s"] - (to["declared_by_log_s"] or 0.0)
    if to["estimated"] and abs(found) > max(1e-3, 5 * to["sigma_s"]):
        out.append(("info", f"time offset: the MEMS stamps are {found * 1e3:+.2f} ms off the "
                    "reference beyond the offset the log declares (estimated and applied; "
                    "declare it in the log)"))
    rej = report["reference_outliers"]["rejected"]
    if rej:
        times = ", ".join(f"{r['time_s']:.1f}" for r in rej[:5])
        out.append(("info", f"reference outliers: {len(rej)} keyframe(s) left out of the "
                    f"reference factors, their chi2 beyond the gate (t = {times}"
                    f"{' ...' if len(rej) > 5 else ''} s; report.reference_outliers)"))
    return out


def _json_coarse(coarse: dict | None) -> dict | None:
    """The coarse stage's biases (memscal.graph.coarse) as JSON, or None where it did not
    run."""
    if coarse is None:
        return None
    return {"gyro_bias_rad_s": np.asarray(coarse["gyro_bias_rad_s"]).tolist(),
            "accel_bias_m_s2": np.asarray(coarse["accel_bias_m_s2"]).tolist(),
            "span_s": coarse["span_s"],
            "meaning": "the first linearization point (from the longest standstill), not a "
                       "prior"}


def _time_offset_report(smoother, c: np.ndarray, sig: np.ndarray) -> dict:
    """The MEMS-to-reference time offset: declared by the log, estimated on top of it."""
    declared = smoother.meta.mems_time_offset_s
    tau, s = float(c[fx.SL_TAU][0]), float(sig[fx.SL_TAU][0])
    gnss = smoother.meta.extra.get("gnss_alignment") or {}
    return {"declared_s": declared, "estimated_s": tau, "sigma_s": s,
            "total_s": (declared or 0.0) + tau,
            # against GNSS alone "declared" includes the coarse search's (gnss_reference)
            "declared_by_log_s": gnss.get("time_offset_declared_by_log_s", declared),
            "coarse_s": gnss.get("time_offset_coarse_s"),
            "estimated": smoother.cfg.estimate_time_offset,
            "prior_sigma_s": float(smoother.prior.sigma[fx.SL_TAU][0]),
            "meaning": "t_mems + total = t_reference for the same motion (the metadata's "
                       "mems_time_offset_s convention)"}


def _timing_report(smoother, m: dict) -> dict:
    """What the clocks did to the IMU stamps, the reference outages (no factor bridges
    them), and the keyframes and intervals left without reference, MEMS or reference IMU."""
    out = smoother.reference_outages()
    clocks = {k: c.report.to_json() for k, c in smoother.clocks.items()}
    warnings = clock_warnings(clocks)
    return {
        "clocks": clocks,
        "reference_outages_s": [[a, b] for a, b in out],
        "reference_outage_seconds": float(sum(b - a for a, b in out)),
        "keyframes_without_reference": int((~smoother.kf.on_reference).sum()),
        "intervals_without_mems": int((~m["mems_ok"]).sum()),
        "intervals_without_reference_imu": (int((~m["rimu_ok"]).sum()) if "rimu_ok" in m
                                            else None),
        "warnings": warnings,
        "note": "keyframes sit on reference samples; inside an outage they have no "
                "reference factors, and the reference's Gauss-Markov error model spans it",
    }


def _residuals(graph, est, kinds) -> dict:
    """Sum of whitened squared errors per factor kind, with the number of factors."""
    out: dict[str, dict] = {}
    for i, kind in enumerate(kinds):
        f = graph.at(i)
        e = 2.0 * f.error(est)
        d = out.setdefault(kind, {"factors": 0, "chi2": 0.0, "dim": 0})
        d["factors"] += 1
        d["chi2"] += float(e)
        d["dim"] += int(f.dim())
    for d in out.values():
        d["chi2_per_dim"] = d["chi2"] / max(d["dim"], 1)
    return out


def compare_with_truth(result: CalibrationResult, truth: CoefficientSet) -> dict:
    """Errors of the estimate against a known truth, in units and in sigmas. The truth's
    matrices are taken relative to its ``mounting`` (else to the estimate's declared one),
    re-expressed relative to the estimate's mounting and, where the estimate's mounting
    was estimated, split the same way (memscal.mounting); the mounting's error is then
    reported on its own ("mounting")."""
    from memscal import mounting as mt

    mr = result.report.get("mounting") or {}
    est_m = result.coefficients.mounting
    c_est = mt.dcm(est_m.rpy_rad if est_m is not None
                   else np.radians(mr.get("rpy_deg", np.zeros(3))))
    c_truth = c_est if truth.mounting is None else mt.dcm(truth.mounting.rpy_rad)
    if truth.mounting is None and mr.get("estimated"):
        c_truth = mt.dcm(np.radians(mr["declared_rpy_deg"]))
    kg = mt.express(truth.gyro.matrix, c_truth, c_est)
    ka = mt.express(truth.accel.matrix, c_truth, c_est)
    mount = None
    if mr.get("estimated"):
        r, kg, ka = mt.split(kg, ka)
        e = mt.rotation_error(np.eye(3), r)      # truth's rotation from the estimate's
        sig = np.radians(np.asarray(mr["sigma_deg"]))
        mount = {"error_deg": np.degrees(e).tolist(), "error_sigma": (e / sig).tolist(),
                 "within_3_sigma": int(np.sum(np.abs(e / sig) <= 3.0))}
    t = np.concatenate([truth.gyro.bias, truth.accel.bias, kg.ravel(), ka.ravel()])
    err = result.calibration - t
    nsig = err / result.sigma
    # held elements are the prior, not estimates: their sigma promises nothing
    held = set((result.report.get("estimated") or {}).get("held_at_prior", []))
    use = np.array([n not in held for n in fx.CAL_NAMES])
    within = np.abs(nsig[use]) <= 3.0
    e, p = err[use], result.covariance[np.ix_(use, use)]
    return {"error": dict(zip(fx.CAL_NAMES, err.tolist(), strict=True)),
            "error_sigma": dict(zip(fx.CAL_NAMES, nsig.tolist(), strict=True)),
            "within_3_sigma": int(within.sum()), "coefficients": int(within.size),
            "held": int((~use).sum()),
            "fraction_within_3_sigma": float(within.mean()),
            "nees": float(e @ np.linalg.solve(p, e)), "mounting": mount}
