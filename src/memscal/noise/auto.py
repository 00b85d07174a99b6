"""The noise model of a log that gives none, from its own static data.

When neither a factory file nor the log's ``factory_coefficients`` give the MEMS unit's
white-noise densities, an estimator would fall back to configured defaults, and its sigmas
would be only as true as those. Instead the longest static span of the MEMS data
(``memscal.noise.static.static_spans``, with the reference's speed) is analysed as
``memscal noise`` does (Allan deviation and fit), and its angle and velocity random walk
fill the missing ``noise_density`` fields. The drift model is taken from the span only where
its Gauss-Markov fit was identified (not an upper bound) and its correlation time is at most
a fifth of the span; otherwise the prior keeps its own.

Both estimators call ``fill_missing_noise`` before building their prior, and report what it
did (``report["noise_model"]``).

Public names: MAX_SCAN_S, MAX_GM_TAU_FRACTION, needs_noise, identify_noise, fill_missing_noise.
"""

from __future__ import annotations

import copy

import numpy as np

from memscal.coefficients import CoefficientSet
from memscal.io.records import ImuSamples, LogMetadata, ReferenceNav

#: source_kind of a prior document made here (a data-sheet profile or zero coefficients
#: with the identified noise), which memscal.graph.prior.prior_document labels as such.
IDENTIFIED_KIND = "identified-noise"
#: A Gauss-Markov drift fitted to a static span is used only where its correlation time is
#: at most this fraction of the span: the Allan deviation of such a drift peaks at 1.89 tau,
#: and the peak must lie within half the longest averaging time (span / 9) for the fit to see
#: it fall again. Beyond that the fit cannot tell a 13-s drift from a 600-s one (a 2-min
#: standstill gave 13 s for a 600-s drift, and the 1-h calibration then took the drift to
#: average out: the accelerometer's 1-g offset 6 sigma off, NEES 69).
MAX_GM_TAU_FRACTION = 1.0 / (2.0 * 9.0 * 1.89)
#: Data searched for a static span, s from the start (a file is read this far ahead).
MAX_SCAN_S = 1800.0


def _prior_doc(factory: CoefficientSet | None, meta: LogMetadata) -> CoefficientSet | None:
    from memscal.graph.prior import prior_document

    return prior_document(factory, meta)[0]


def needs_noise(factory: CoefficientSet | None, meta: LogMetadata) -> bool:
    """True where the prior's source gives no white-noise density for a triad."""
    doc = _prior_doc(factory, meta)
    return doc is None or doc.gyro.noise_density is None or doc.accel.noise_density is None


def identify_noise(mems: ImuSamples, reference: ReferenceNav | None, rate_hz: float,
                   origin: str = "the log") -> dict | None:
    """Noise of the longest static span of ``mems`` (None if it has none): {"span_s",
    "gyro_noise_density", "accel_noise_density", "gyro_gauss_markov",
    "accel_gauss_markov" (None where not identified), "origin"}."""
    from memscal.noise.model import analyze_static
    from memscal.noise.static import StaticRecord, static_spans

    dt = 1.0 / rate_hz
    speed = None
    if reference is not None and len(reference):
        speed = np.hypot(reference.vel_ned_m_s[:, 0], reference.vel_ned_m_s[:, 1])
    spans = static_spans(mems.time_s, mems.dtheta_rad, mems.dvel_m_s, dt,
                         None if speed is None else reference.time_s, speed)
    if not spans:
        return None
    a, b = spans[0]
    k0, k1 = np.searchsorted(mems.time_s, [a, b])
    steps = np.diff(mems.time_s[k0:k1])
    if k1 - k0 < 100 or steps.max() > 1.5 * np.median(steps):
        return None
    rec = StaticRecord(mems.dtheta_rad[k0:k1], mems.dvel_m_s[k0:k1], dt, float(a), float(b),
                       origin)
    model = analyze_static(rec)
    span = b - a

    def drift(sensor):
        gm = sensor.gauss_markov
        if "fit" in " ".join(sensor.gauss_markov_from) and np.all(
                gm.tau_s <= MAX_GM_TAU_FRACTION * span):
            return gm
        return None

    return {"span_s": [float(a), float(b)],
            "gyro_noise_density": model.gyro.noise_density,
            "accel_noise_density": model.accel.noise_density,
            "gyro_gauss_markov": drift(model.gyro), "accel_gauss_markov": drift(model.accel),
            "origin": f"identified from the static span {a:.1f} .. {b:.1f} s of {origin}"}


def fill_missing_noise(factory: CoefficientSet | None, meta: LogMetadata,
                       noise: dict | None):
    """(factory, metadata, report): the prior's missing noise fields filled from
    ``noise`` (identify_noise), on a copy of the factory file if given, else of the log's
    factory coefficients, else on zero coefficients of raw data; fields the prior has are
    kept."""
    doc = _prior_doc(factory, meta)
    report = {"source": "the prior (factory file or log metadata)" if doc is not None
              and not needs_noise(factory, meta) else "configuration defaults",
              "identified": None}
    if noise is None or not needs_noise(factory, meta):
        return factory, meta, report
    out = copy.deepcopy(doc) if doc is not None else CoefficientSet.zero(
        source_kind="user", source_detail="unknown unit: the configuration's broad defaults "
                                          "(memscal.imu_models.UNKNOWN)")
    if factory is None and meta.factory_coefficients is None:
        out.source_kind = IDENTIFIED_KIND      # a prior of our own, not the user's file
    filled = []
    for name in ("gyro", "accel"):
        sc = getattr(out, name)
        if sc.noise_density is None:
            sc.noise_density = np.asarray(noise[f"{name}_noise_density"], float).copy()
            filled.append(f"{name}.noise_density")
            gm = noise[f"{name}_gauss_markov"]
            if sc.gauss_markov is None and gm is not None:
                sc.gauss_markov = copy.deepcopy(gm)
                filled.append(f"{name}.gauss_markov")
    report = {"source": noise["origin"], "identified": {
        "span_s": noise["span_s"], "filled": filled,
        "gyro_noise_density_rad_sqrt_s": noise["gyro_noise_density"],
        "accel_noise_density_m_s_sqrt_s": noise["accel_noise_density"]}}
    if factory is not None or meta.factory_coefficients is None:
        return out, meta, report
    meta = copy.copy(meta)
    meta.factory_coefficients = out.to_json()
    return None, meta, report
