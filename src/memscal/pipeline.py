"""The two-level calibration of the paper and its proof: factory bench -> dynamic (in the car)
-> verification by free-inertial navigation (Chernodarov et al. 2022, sections II-IV, figures
4-6 and the table of section IV).

1. **Bench**: memscal.bench.calibrate_bench on the bench session gives the unit's biases, scale
   factors and misalignments with sigmas (errors of the raw data at the bench).
2. **Dynamic**: the factor-graph smoother (memscal.graph) on the drive log of raw MEMS data,
   with the bench coefficients as prior mean and their sigmas grown by the unit's turn-on to
   turn-on and bench-to-car change (``repeatability``, memscal.bench.add_repeatability): its
   result describes all errors of the raw drive data, and its eq. 6 identification the drift
   models.
3. **Verification**: free-inertial navigation of the drive from the end of its stationary part
   (memscal.nav.free_inertial), dS(t) against the reference, with

   (1) no calibration (raw data),
   (2) the bench coefficients,
   (3) the bench + dynamic coefficients (the smoother's result),
   (4) (3) plus the identified drift models: the smoother's Gauss-Markov drift estimate at the
       start of free navigation, b0, propagated as the identified first-order model predicts
       it without measurements, b(t) = b0 exp(-A (t - t0)) with A from eq. 6 (what the
       unit's processor can do when GNSS is lost: the paper's "model identification").

   and the equivalent gyro drift of each, eps = dS / (R t) fitted over the run
   (memscal.nav.metrics.equivalent_gyro_drift_rad_s).

Public names: PipelineResult, Variant, run_pipeline, predicted_drift, write_report,
VARIANT_LABELS, TRUTH_LABEL.
"""

from __future__ import annotations

import html
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from memscal.coefficients import CoefficientSet, save_coefficients
from memscal.errors import MemscalError
from memscal.io.records import CalibrationLog
from memscal.jsonfile import to_json_types, write_text_atomic
from memscal.nav.free_inertial import FreeInertialResult, default_start_s, free_inertial

VARIANT_LABELS = ("(1) no calibration", "(2) bench only", "(3) bench + dynamic",
                  "(4) bench + dynamic + drift models")
TRUTH_LABEL = "true coefficients (simulation)"


@dataclass
class Variant:
    """One verification run: label, the coefficients used, the free-inertial result."""

    label: str
    coefficients: CoefficientSet | None
    nav: FreeInertialResult

    def row(self) -> dict:
        return {"variant": self.label, **self.nav.summary()}


@dataclass
class PipelineResult:
    bench: object                        # memscal.bench.BenchResult
    prior: CoefficientSet                # bench coefficients with repeatability sigmas
    dynamic: object                      # memscal.graph.result.CalibrationResult
    variants: list[Variant]
    start_s: float
    timings_s: dict

    def table(self) -> list[dict]:
        return [v.row() for v in self.variants]


def predicted_drift(log: CalibrationLog, dynamic, start_s: float
                    ) -> tuple[np.ndarray, np.ndarray]:
    """(gyro rad/s, accel m/s^2) drift series (N, 3) over the log's MEMS samples: zero
    before ``start_s``, then b0 exp(-A (t - start_s)) with b0 the smoother's drift estimate
    of the keyframe interval holding ``start_s`` and A the identified (eq. 6) coefficients
    of the result's coefficients."""
    t = log.mems.time_s
    k = int(np.clip(np.searchsorted(dynamic.keyframe_time_s, start_s, side="right") - 1, 0,
                    dynamic.drift.shape[0] - 1))
    b0 = dynamic.drift[k]                                   # [accel x3, gyro x3]
    dt = np.maximum(t - start_s, 0.0)[:, None]
    after = (t >= start_s)[:, None]
    out = []
    for b, sensor in ((b0[3:], dynamic.coefficients.gyro), (b0[:3], dynamic.coefficients.accel)):
        gm = sensor.gauss_markov
        a = np.zeros(3) if gm is None else np.asarray(gm.A, float)
        out.append(np.where(after, b[None, :] * np.exp(-a[None, :] * dt), 0.0))
    return out[0], out[1]


def run_pipeline(session, segments, log: CalibrationLog, bench_method: str = "filter",
                 repeatability: str = "gkv10-bench", smoother_config=None, noise=None,
                 table_errors=None, truth: CoefficientSet | None = None,
                 progress=None) -> PipelineResult:
    """Bench calibration of ``session`` (its ``segments``), dynamic calibration of the drive
    ``log`` (raw MEMS data) from it, and the four verification runs.

    noise: optional memscal.noise.model.NoiseFields (``memscal noise``) for the drift and
    noise models of both levels' coefficients; truth: the unit's true coefficients during the
    drive (simulation), navigated as a fifth, reference run; progress(phase, fraction)."""
    import time

    from memscal.bench import add_repeatability, calibrate_bench
    from memscal.gnss_reference import reference_kind, with_gnss_reference
    from memscal.graph import SmootherConfig, calibrate

    if reference_kind(log) != "ins":
        # one alignment and time-offset search for the calibration and all four runs
        log = with_gnss_reference(log)
    report = progress or (lambda phase, frac: None)
    if log.metadata.factory_coefficients is not None:
        raise MemscalError("drive log: its metadata says the unit already applied factory "
                           "coefficients (factory_coefficients); the pipeline needs the raw "
                           "MEMS data that the bench calibrated")
    timings = {}
    t0 = time.perf_counter()
    report("bench", 0.0)
    drift_doc = None
    if noise is not None:
        from memscal.noise.model import apply_noise

        drift_doc = apply_noise(CoefficientSet.zero(), noise)
    bench = calibrate_bench(session, segments, method=bench_method, table_errors=table_errors,
                            drift=drift_doc)
    bench_coeffs = bench.coefficients
    if noise is not None:
        bench_coeffs = apply_noise(bench_coeffs, noise)
    prior = add_repeatability(bench_coeffs, repeatability)
    prior.report = dict(prior.report, repeatability_profile=repeatability)
    timings["bench_s"] = time.perf_counter() - t0

    t1 = time.perf_counter()
    dynamic = calibrate(log, smoother_config or SmootherConfig(), factory=prior,
                        progress=lambda ph, f, est: report(f"dynamic {ph}", 0.05 + 0.8 * f))
    timings["dynamic_s"] = time.perf_counter() - t1

    t2 = time.perf_counter()
    start = default_start_s(log)
    report("verify", 0.85)
    variants = [Variant(VARIANT_LABELS[0], None, free_inertial(log, CoefficientSet.zero(),
                                                                start)),
                Variant(VARIANT_LABELS[1], bench_coeffs, free_inertial(log, bench_coeffs,
                                                                        start)),
                Variant(VARIANT_LABELS[2], dynamic.coefficients,
                        free_inertial(log, dynamic.coefficients, start))]
    gyro_drift, accel_drift = predicted_drift(log, dynamic, start)
    variants.append(Variant(VARIANT_LABELS[3], dynamic.coefficients, free_inertial(
        log, dynamic.coefficients, start, gyro_drift_rad_s=gyro_drift,
        accel_drift_m_s2=accel_drift)))
    if truth is not None:
        variants.append(Variant(TRUTH_LABEL, truth, free_inertial(log, truth, start)))
    timings["verify_s"] = time.perf_counter() - t2
    report("done", 1.0)
    return PipelineResult(bench, prior, dynamic, variants, start, timings)


def _markdown(rows: list[dict], title: str) -> str:
    lines = [f"# {title}", "",
             f"Free-inertial navigation from t = {rows[0]['start_s']:.0f} s for "
             f"{rows[0]['duration_s']:.0f} s; dS = circular position error against the "
             "reference; equivalent gyro drift eps from dS ~ R eps t (least squares).", "",
             "| variant | final dS, km | max dS, km | equivalent gyro drift, deg/h |",
             "|---|---:|---:|---:|"]
    for r in rows:
        lines.append(f"| {r['variant']} | {r['final_ds_m'] / 1e3:.3f} | "
                     f"{r['max_ds_m'] / 1e3:.3f} | {r['equivalent_gyro_drift_deg_h']:.4f} |")
    b, d = rows[1]["max_ds_m"], rows[2]["max_ds_m"]
    lines += ["", f"Bench + dynamic calibration reduced the maximum dS {b / d:.1f}x against "
              "bench only (the paper: 6x).", "", "![dS(t)](ds.png)", ""]
    return "\n".join(lines)


def _html(rows: list[dict], title: str) -> str:
    cells = "".join(
        f"<tr><td>{html.escape(r['variant'])}</td><td>{r['final_ds_m'] / 1e3:.3f}</td>"
        f"<td>{r['max_ds_m'] / 1e3:.3f}</td><td>{r['equivalent_gyro_drift_deg_h']:.4f}</td>"
        "</tr>" for r in rows)
    gain = rows[1]["max_ds_m"] / rows[2]["max_ds_m"]
    return (f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}"
            "</title><style>body{font-family:sans-serif;max-width:70em;margin:2em auto}"
            "table{border-collapse:collapse}td,th{border:1px solid #999;padding:.3em .8em;"
            "text-align:right}td:first-child{text-align:left}</style></head><body>"
            f"<h1>{html.escape(title)}</h1><p>Free-inertial navigation from t = "
            f"{rows[0]['start_s']:.0f} s for {rows[0]['duration_s']:.0f} s. dS: circular "
            "position error against the reference; equivalent gyro drift from "
            "dS ~ R eps t.</p><table><tr><th>variant</th><th>final dS, km</th>"
            "<th>max dS, km</th><th>equivalent gyro drift, deg/h</th></tr>"
            f"{cells}</table><p>Bench + dynamic reduced the maximum dS {gain:.1f}x against "
            "bench only (the paper: 6x).</p><img src='ds.png' style='max-width:100%'>"
            "</body></html>\n")


def write_report(result: PipelineResult, out_dir: str | Path, title: str = "memscal pipeline"
                 ) -> dict[str, Path]:
    """Write bench.json, dynamic.json, ds.png, verification.json, report.md, report.html
    into ``out_dir``; returns their paths."""
    from memscal.plots import plot_ds

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {k: out / v for k, v in (("bench", "bench.json"), ("prior", "dynamic_prior.json"),
                                     ("dynamic", "dynamic.json"), ("plot", "ds.png"),
                                     ("table", "verification.json"),
                                     ("markdown", "report.md"), ("html", "report.html"))}
    save_coefficients(result.bench.coefficients, paths["bench"])
    save_coefficients(result.prior, paths["prior"])
    dyn = result.dynamic.coefficients
    dyn.report = dict(result.dynamic.report, prior="bench coefficients with repeatability "
                      "sigmas (dynamic_prior.json)")
    save_coefficients(dyn, paths["dynamic"])
    rows = result.table()
    plot_ds({v.label: (v.nav.time_s - v.nav.start_s, v.nav.ds_m) for v in result.variants},
            paths["plot"], title=f"{title}: free-inertial dS, the paper's figures 4-6")
    doc = {"title": title, "start_s": result.start_s, "variants": rows,
           "bench_only_over_bench_dynamic_max_ds": rows[1]["max_ds_m"] / rows[2]["max_ds_m"],
           "variant_4": "variant 3 plus the smoother's drift estimate at the start, "
                        "propagated by the identified (eq. 6) Gauss-Markov models",
           "timings_s": result.timings_s, "files": {k: str(v) for k, v in paths.items()}}
    write_text_atomic(paths["table"], json.dumps(to_json_types(doc), indent=2) + "\n")
    write_text_atomic(paths["markdown"], _markdown(rows, title))
    write_text_atomic(paths["html"], _html(rows, title))
    return paths
