"""The dynamic-calibration smoother: builds the graph of memscal.graph.factors from a log,
eliminates it chunk by chunk while the data stream in (memscal.graph.elimination: gtsam's
QR elimination onto the globals and the chunk's last keyframes), then relinearizes fully:
re-preintegrates the MEMS data with the current coefficients and solves again until the
calibration no longer moves (so the result is exact at convergence).

Usage, streaming (what the service does)::

    cal = Smoother(metadata, config, factory=None, progress=callback)
    for batch in ...: cal.add(mems=..., reference=..., reference_imu=...); cal.step()
    result = cal.finish()

or through memscal.graph.stream (``calibrate(log)``, ``calibrate_file(path)``), the one
path every caller takes. ``solve_batch_lm`` solves the first linearization of
the same graph with Levenberg-Marquardt, for verification of the chunked solves.

Public names: Smoother, PartialEstimate, solve_batch_lm.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import gtsam
import numpy as np

from memscal.coefficients import CoefficientSet
from memscal.errors import MemscalError
from memscal.graph import drift_fit, groups, problem, reference_fit
from memscal.graph import factors as fx
from memscal.graph._kernels import interval_subdeltas, matrix_error_sensitivities
from memscal.graph.config import SmootherConfig
from memscal.graph.elimination import (
    ChunkedElimination,
    chunk_plan,
    keyframe_of,
    kind_of,
    solve_linear,
)
from memscal.graph.prior import CalibrationPrior
from memscal.graph.stream_buffer import MappedArena, StreamBuffer, release_pages
from memscal.io.records import CalibrationLog, ImuSamples, LogMetadata, ReferenceNav
from memscal.io.timing import SampleClock
from memscal.nav import increments, transform
from memscal.nav.epochs import Epochs, outages, select_epochs
from memscal.nav.error_model import correct
from memscal.reference_model import FamilyErrors
from memscal.resources import trim_heap


@dataclass
class PartialEstimate:
    """Calibration estimate available while the log is still being processed."""

    time_s: float                 # data processed up to this log time, s
    keyframes: int
    calibration: np.ndarray       # (24,) C, see factors.CAL_NAMES
    sigma: np.ndarray             # (24,) 1-sigma


#: Lever-arm rounds (calibrate --estimate ...,lever-arm): at most this many re-solves, and
#: none once the fit's correction is within this Mahalanobis length of zero.
LEVER_ARM_ROUNDS = 3
LEVER_ARM_CONVERGENCE = 1.0
#: Reference outliers (a GNSS fix that jumps, a glitch of the reference INS): after the
#: first full solve, the reference factors whose chi2 exceeds this many times their
#: dimension, times the median chi2/dim of their family where that is above 1 (a mis-scaled
#: model is the adaptation's business, not an outlier), are the candidates. Those within a
#: factor OUTLIER_SPREAD of the largest take their keyframes out of the reference factors
#: and the log is solved again (an outlier pulls its neighbours' residuals up too: they go
#: free once it is out), up to OUTLIER_ROUNDS times. Under a true model a 3-dim factor
#: passes 12 x 3 = 36 with probability 1 - 1e-7. Where more than MAX_OUTLIER_FRACTION of a
#: family are candidates, none goes: that is the model, not outliers.
OUTLIER_CHI2_PER_DIM = 12.0
OUTLIER_SPREAD = 4.0
OUTLIER_ROUNDS = 5
MAX_OUTLIER_FRACTION = 0.05
#: The largest time offset (s) the MEMS stamps are moved by when relinearizing; larger
#: offsets are declared in the log (mems_time_offset_s).
TAU_LIN_MAX_S = 0.1


@dataclass
class _Lin:
    """Current corrections applied to the data before preintegration."""

    bg: np.ndarray
    ba: np.ndarray
    kg: np.ndarray
    ka: np.ndarray
    drift: np.ndarray = field(default_factory=lambda: np.zeros((0, 6)))  # (K, 6) [acc, gyro]
    # the reference's attitude error as estimated: the Earth terms' body axes (final passes)
    att_err: problem.AttitudeErrors | None = None
    tau: float = 0.0            # time offset applied to the MEMS stamps, s (fx.SL_TAU)

    def as_dict(self) -> dict:
        return {"bg": self.bg, "ba": self.ba, "kg": self.kg, "ka": self.ka, "tau": self.tau}

    @classmethod
    def from_c(cls, c: np.ndarray, drift: np.ndarray,
               att_err: problem.AttitudeErrors | None = None) -> _Lin:
        # a time offset beyond TAU_LIN_MAX_S is not a lag but a wrong model (an undeclared
        # flipped mounting drove it to -1 s): the stamps move at most that far, and the
        # verdict says what is wrong
        tau = float(np.clip(c[fx.SL_TAU][0], -TAU_LIN_MAX_S, TAU_LIN_MAX_S))
        return cls(c[fx.SL_BG].copy(), c[fx.SL_BA].copy(), c[fx.SL_KG].reshape(3, 3).copy(),
                   c[fx.SL_KA].reshape(3, 3).copy(), drift, att_err, tau)


#: What the drift factors need of each interval (memscal.graph.factors.drift_factors).
_INTERVAL_KEYS = ("u_a", "u_g", "du_a", "du_g", "m_aa", "m_ag", "m_gg")
_MAPS = ("m_aa", "m_ag", "m_gg")


def _interval(m: dict, j: int) -> dict:
    """Interval j's mean corrected specific force and rate, their rates of change and the
    maps of a matrix error onto the effective biases (m_aa, m_ag, m_gg: (3, 9))."""
    return {k: m[k][j] for k in _INTERVAL_KEYS}


def _interval_rows(m: dict) -> np.ndarray:
    """(n, 93) rows [u_a, u_g, du_a, du_g, m_aa, m_ag, m_gg (27 each)] of the intervals."""
    n = m["u_a"].shape[0]
    return np.hstack([m["u_a"], m["u_g"], m["du_a"], m["du_g"],
                      *(m[k].reshape(n, 27) for k in _MAPS)])


#: Intervals per block of _measurements (~30 MB of per-sample arrays at 100 Hz).
MEASURE_BLOCK = 500


def _joined(parts: list[dict]) -> dict:
    """Per-interval outputs of consecutive blocks, joined: arrays concatenated, or, where
    the blocks' sub-sample counts differ (an interval shorter than imu_substeps samples),
    lists of per-interval arrays (the factors only index them)."""
    if len(parts) == 1:
        return parts[0]
    out = {}
    for key in parts[0]:
        arrays = [p[key] for p in parts]
        if all(np.ndim(x) > 0 and x.shape[1:] == arrays[0].shape[1:] for x in arrays):
            out[key] = np.concatenate(arrays)
        else:
            out[key] = [row for x in arrays for row in x]
    return out


#: The pseudo-samples of each interval (the IMU factors' inputs, ~2 kB per interval).
_PSEUDO_KEYS = ("w_sub", "a_sub", "dt_sub", "rimu_w", "rimu_a", "rimu_dt")


class _MappedRows:
    """The pseudo-samples of a pass over the whole log, block after block, in file-backed
    arenas (memscal.graph.stream_buffer): once the factors are built, only the noise
    adaptation reads them again, and held in memory they were ~10 MB per hour of log.
    Readers release the pages as they go (release_pages)."""

    def __init__(self, intervals: int):
        self._intervals = intervals
        self._arenas: dict[str, MappedArena] = {}
        self._parts: dict[str, list[tuple[tuple[int, int], tuple[int, ...]]]] = {}

    def take(self, part: dict) -> None:
        """Move ``part``'s pseudo-samples into the arenas (each sized for every interval
        at the first part's sub-sample count, so consecutive parts adjoin)."""
        for k in _PSEUDO_KEYS:
            if k in part:
                arr = np.asarray(part.pop(k), np.float64)
                arena = self._arenas.get(k)
                if arena is None:
                    arena = self._arenas[k] = MappedArena(
                        self._intervals * int(np.prod(arr.shape[1:])))
                self._parts.setdefault(k, []).append((arena.put(arr), arr.shape))
                arena.release()

    def joined(self) -> dict:
        """Per key one view over every part, or where the parts' sub-sample counts differ
        (an interval shorter than imu_substeps samples), a list of per-interval views."""
        out = {}
        for k, arena in self._arenas.items():
            parts = self._parts[k]
            shape0 = parts[0][1]
            if arena.segments == 1 and all(sh[1:] == shape0[1:] for _, sh in parts):
                out[k] = arena.get(parts[0][0], (sum(sh[0] for _, sh in parts), *shape0[1:]))
            else:
                out[k] = [row for handle, sh in parts for row in arena.get(handle, sh)]
        return out


def _blocks(ranges: list[tuple[int, int]]):
    """The blocks (a, b) of interval ranges (lo, hi): each range cut every MEASURE_BLOCK
    intervals."""
    for lo, hi in ranges:
        for a in range(lo, hi, MEASURE_BLOCK):
            yield a, min(a + MEASURE_BLOCK, hi)


#: The per-keyframe entries of a block's static inputs (Smoother._static).
_KEYFRAME_KEYS = ("times", "rest", "on_ref", "rate_b")


def _joined_keyframes(statics: list[dict]) -> dict:
    """The per-keyframe static inputs of consecutive blocks (each block holds its last
    keyframe, the next block's first), joined; the blocks then hold views of the joined
    arrays, so the rows are kept once. A block's last row becomes the next block's first:
    the same keyframe and reference sample (its interval's gravity is the next block's),
    and a block's own computations read its intervals' starts only."""
    if len(statics) == 1:
        return {k: statics[0][k] for k in (*_KEYFRAME_KEYS, "ref")}
    out = {k: np.concatenate([st[k][:-1] for st in statics[:-1]] + [statics[-1][k]])
           for k in _KEYFRAME_KEYS}
    refs = [st["ref"] for st in statics]
    out["ref"] = problem.ReferenceAtKeyframes(**{
        f: np.concatenate([r.__dict__[f][:-1] for r in refs[:-1]] + [refs[-1].__dict__[f]])
        for f in refs[0].__dict__})
    start = 0
    for st in statics:
        rows = slice(start, start + st["times"].size)
        for k in _KEYFRAME_KEYS:
            st[k] = out[k][rows]
        st["ref"] = problem.ReferenceAtKeyframes(
            **{f: v[rows] for f, v in out["ref"].__dict__.items()})
        start = rows.stop - 1
    return out


def _release_pseudo(m: dict) -> None:
    """Unmap the pages of the pseudo-samples read so far (where file-backed; a list of
    per-interval rows spans its arena's first and, where it grew, last segment)."""
    for k in _PSEUDO_KEYS:
        v = m.get(k)
        for arr in ((v[0], v[-1]) if isinstance(v, list) and v else (v,)):
            release_pages(arr)


def _interval_of_row(row: np.ndarray) -> dict:
    """The _INTERVAL_KEYS of one interval's row (93,) or of many rows (n, 93)
    (_interval_rows), as views."""
    lead = row.shape[:-1]
    out = {"u_a": row[..., 0:3], "u_g": row[..., 3:6], "du_a": row[..., 6:9],
           "du_g": row[..., 9:12]}
    for i, k in enumerate(_MAPS):
        out[k] = row[..., 12 + 27 * i:39 + 27 * i].reshape(*lead, 3, 9)
    return out


def _matrix_maps(dth, dv, dt, rel, lin) -> dict:
    """Per interval, the maps of a matrix error vec(K - K^) onto (I + K^) B, the effective
    biases (times I + K^) that move the interval's preintegrated rotation and velocity as
    that error of the data does (memscal.graph._kernels.matrix_error_sensitivities):

        (I + Kg^) Bg = m_gg vec(dKg),   (I + Ka^) Ba = m_aa vec(dKa) + m_ag vec(dKg)

    m_gg matches the rotation, m_aa the velocity; m_ag takes out of the accelerometer's
    share what Bg does to the velocity through the attitude it builds up, which is not
    what the gyro matrix error does where the rate changes within the interval (a rotation
    of the triads against the body then looked observed, pulled by gravity). For data
    constant within the interval m_aa vec(dK) = dK u, m_gg likewise, m_ag = 0."""
    eye = np.eye(3)
    t_a, t_g = np.linalg.inv(eye + lin.ka), np.linalg.inv(eye + lin.kg)
    g, w, vb, vk, tb, tk = matrix_error_sensitivities(dth, dv, dt, rel, t_a, t_g)
    b_g = np.linalg.solve(tb, tk)                              # Bg per vec(dKg)
    gi = np.linalg.inv(g)
    return {"m_gg": (eye + lin.kg) @ b_g, "m_aa": (eye + lin.ka) @ gi @ w,
            "m_ag": (eye + lin.ka) @ gi @ (vk - vb @ b_g)}


def drift_process(pr, dt: np.ndarray, lo: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The MEMS drift's Gauss-Markov transitions over intervals lo.. of lengths dt (s)
    under prior pr: (phi_a (K, 3), phi_g (K, 3), process sigma (K, 6) [accel, gyro]); the
    chain's first interval carries the stationary prior (phi 0, the full sigma)."""
    # the step from interval k-1 to k spans the mean of their lengths
    dtm = 0.5 * (dt + np.concatenate([dt[:1], dt[:-1]]))
    phi_a = np.exp(-pr.gm_a_accel[None, :] * dtm[:, None])
    phi_g = np.exp(-pr.gm_a_gyro[None, :] * dtm[:, None])
    q = pr.gm_sigma[None, :] * np.sqrt(1.0 - np.hstack([phi_a, phi_g]) ** 2)
    if lo == 0:
        phi_a[0], phi_g[0] = 0.0, 0.0
        q[0] = pr.gm_sigma
    return phi_a, phi_g, np.maximum(q, 1e-15)


def _differenced_cov(phi: np.ndarray, cov: np.ndarray,
                     model: FamilyErrors) -> np.ndarray:
    """Covariance of e(k+1) - phi e(k) for a reference error e = g + w: the Gauss-Markov
    part's innovation (1 - phi^2) s_g^2 S plus the white part (reported-relative and
    floor) of both samples, (1 + phi^2) (s_w^2 S + floor^2 I). cov: (K, 3, 3) reported."""
    p2 = (phi**2)[:, None, None]
    white = model.white_scale**2 * cov + model.floor**2 * np.eye(3)[None]
    return (1.0 - p2) * model.gm_scale**2 * cov + (1.0 + p2) * white


def _absolute_scale(gm_ref: bool, model: FamilyErrors, dt_s: float) -> float:
    """Variance factor of an absolute reference factor: the stationary prior of the first
    keyframe (Gauss-Markov model, s_g^2 + s_w^2), or every keyframe's factor inflated by
    tau / dt (the "inflated" model)."""
    if gm_ref:
        return model.gm_scale**2 + model.white_scale**2
    return max(1.0, model.tau_s / dt_s) * model.gm_scale**2 + model.white_scale**2


def _check_increasing(name: str, rec, buf: StreamBuffer) -> None:
    """Stream pieces must follow each other in time (the log validator reports the samples
    of a file that do not; this guards the streaming interface)."""
    if rec is None or len(rec) == 0:
        return
    t = rec.time_s
    last = buf.last_raw_time
    if (last is not None and t[0] <= last) or np.any(np.diff(t) <= 0):
        at = t[0] if last is not None and t[0] <= last else t[1:][np.diff(t) <= 0][0]
        raise MemscalError(f"{name} samples do not follow each other in time at t = {at:.6f} s "
                           f"(a piece repeated or out of order)")
    buf.last_raw_time = float(t[-1])


class Smoother:
    """Streaming factor-graph calibration of one MEMS unit against the reference."""

    def __init__(self, metadata: LogMetadata, config: SmootherConfig | None = None,
                 factory: CoefficientSet | None = None,
                 progress: Callable[[str, float, PartialEstimate | None], None] | None = None,
                 expected_end_s: float | None = None):
        self.meta = metadata
        self.cfg = config or SmootherConfig()
        self.prior = CalibrationPrior.from_sources(metadata, factory, self.cfg)
        self.progress = progress or (lambda phase, frac, est: None)
        self.expected_end_s = expected_end_s
        self._mems, self._ref, self._rimu = StreamBuffer(), StreamBuffer(), StreamBuffer()
        # the one place where stamps are regularized and the MEMS clock offset is applied
        self.clocks = {"mems": SampleClock(metadata.mems_rate_hz, metadata.mems_time_offset_s,
                                           self.cfg.regularize_stamps, "MEMS")}
        self._spacing: dict[str, float] = {}     # median sample spacing per stream, s
        self._prev_ref: dict | None = None       # last keyframe on the reference (factors)
        self.lin = _Lin.from_c(self.prior.mean, np.zeros((0, 6)))
        self.elim: ChunkedElimination | None = None   # the streaming pass's elimination
        self.theta: gtsam.Values | None = None         # ... and its linearization point
        self.k_done = 0            # intervals already in the graph
        self.kf: Epochs | None = None
        self.timings: dict[str, float] = {"preintegration": 0.0, "elimination": 0.0,
                                         "final": 0.0}
        self.partials: list[PartialEstimate] = []
        self._t0 = None
        # each streaming chunk's intervals: mean corrected [specific force, rate] and their
        # rates of change (_interval_rows)
        self._u_chunks: list[np.ndarray] = []
        self._zero_bias_values = gtsam.Values()   # B(0 .. count-1) at zero (_zero_biases)
        self._zero_bias_count = 0
        self._static_cache: dict = {}
        self._chunk_lins: list[tuple[int, int, _Lin]] = []
        self._kf_all: Epochs | None = None
        self._chunks_done = 0
        self._run_of: dict[int, int] = {}   # keyframe at rest -> first keyframe of its stretch
        self._standstill_factors: dict[int, list[int]] = {}  # stretch -> indices in the graph
        # reference outliers: keyframe -> why it left the reference factors; and the
        # keyframe each reference factor of the last graph observes
        self.rejected: dict[int, dict] = {}
        self._reference_factor_kf: dict[int, int] = {}
        self.nhc_scale = 1.0           # the vehicle constraints' sigma scale (_tune_vehicle)
        self.gauss_newton: list[float] = []   # the last final solve's steps (_solve)

    def start_from_coarse(self, coarse: dict | None) -> None:
        """Linearize the first chunks at the coarse-stage biases (memscal.graph.coarse)
        instead of the prior mean; the prior itself is unchanged. Reported in
        ``report["coarse"]``."""
        self.coarse = coarse
        if coarse is None:
            return
        c = self.prior.mean.copy()
        c[fx.SL_BG] = coarse["gyro_bias_rad_s"]
        c[fx.SL_BA] = coarse["accel_bias_m_s2"]
        self.lin = _Lin.from_c(c, np.zeros((0, 6)))

    # ----------------------------------------------------------------------------- data
    def reserve(self, mems: int = 0, reference: int = 0, reference_imu: int = 0) -> None:
        """Expected sample counts (e.g. from the log's summary): buffers are allocated once
        at that size instead of growing by doubling."""
        self._mems.capacity_hint = mems
        self._ref.capacity_hint = reference
        self._rimu.capacity_hint = reference_imu

    def add(self, mems: ImuSamples | None = None, reference: ReferenceNav | None = None,
            reference_imu: ImuSamples | None = None) -> None:
        """Append consecutive pieces of the log (any of the three streams), with their times
        as logged: the IMU streams pass through their SampleClock (stamps regularized, the
        MEMS clock offset of the metadata applied) on the way in."""
        for name, rec, buf in (("MEMS", mems, self._mems), ("reference", reference, self._ref),
                               ("reference IMU", reference_imu, self._rimu)):
            _check_increasing(name, rec, buf)
        self._mems.add(self.clocks["mems"].push(mems))
        self._ref.add(reference)
        if reference_imu is not None and len(reference_imu):
            if "reference_imu" not in self.clocks:
                rate = self.meta.reference_imu_rate_hz or 1.0 / increments.sample_spacing(
                    reference_imu.time_s)
                self.clocks["reference_imu"] = SampleClock(rate, 0.0, self.cfg.regularize_stamps,
                                                           "reference IMU")
            self._rimu.add(self.clocks["reference_imu"].push(reference_imu))

    def _flush_clocks(self) -> None:
        self._mems.add(self.clocks["mems"].flush())
        if "reference_imu" in self.clocks:
            self._rimu.add(self.clocks["reference_imu"].flush())

    def _stream_spacing(self, name: str, time_s: np.ndarray) -> float:
        """Median spacing of a stream, measured once from its first samples."""
        if name not in self._spacing:
            self._spacing[name] = increments.sample_spacing(time_s[:20000])
        return self._spacing[name]

    def _tau_margin(self) -> float:
        return TAU_LIN_MAX_S if self.cfg.estimate_time_offset else 0.0

    def _keyframes(self, final: bool) -> Epochs | None:
        mems, ref = self._mems.get(), self._ref.get()
        if mems is None or ref is None or len(mems) < 8 or len(ref) < 2:
            return None
        rimu = self._rimu.get() if self.cfg.use_increments else None
        if rimu is not None and len(rimu) < 8:
            return None
        if self._t0 is None:
            # keyframes on reference sample instants: the reference factors use its samples
            # as they are (slerp between samples 10 ms apart errs by ~ dt^2/8 |domega/dt|,
            # 4e-6 rad in a turn, as much as the reference's own error change in a second)
            # (and TAU_LIN_MAX_S inside the MEMS data, where the time offset moves them)
            t_first = max(mems.time_s[0] + self._tau_margin(), ref.time_s[0])
            if rimu is not None:
                t_first = max(t_first, rimu.time_s[0])
            j = min(int(np.searchsorted(ref.time_s, t_first - 1e-9)), len(ref) - 1)
            self._t0 = float(ref.time_s[j])
        t_end = min(mems.time_s[-1] - self._tau_margin(), ref.time_s[-1])
        if rimu is not None:
            t_end = min(t_end, rimu.time_s[-1])
        if not final:
            t_end -= 2.0 * self.cfg.keyframe_dt_s       # leave room for interpolation
        if t_end - self._t0 < self.cfg.keyframe_dt_s:
            return None
        spacing = self._stream_spacing("reference", ref.time_s)
        self._kf_all = select_epochs(ref.time_s, spacing, self._t0, t_end,
                                                self.cfg.keyframe_dt_s, previous=self._kf_all)
        return self._kf_all

    # ------------------------------------------------------------ measurements per chunk
    def _static(self, kf: Epochs, lo: int, hi: int) -> dict:
        """What the block of intervals lo..hi-1 needs that does not depend on the
        calibration estimate: its keyframe times, the reference window around it with its
        outages bridged by dead reckoning (for the Earth terms and the starting poses
        only), the body rate and the reference at the keyframes, and which stand still.
        Cached: every pass over the log cuts it into the same blocks (_final_ranges)."""
        key = (lo, hi)
        if key in self._static_cache:
            return self._static_cache[key]
        mems, meta, cfg = self._mems.get(), self.meta, self.cfg
        times = kf.time_s[lo:hi + 1]
        dt_m = self._stream_spacing("mems", mems.time_s)
        first_dt = 1.0 / meta.mems_rate_hz
        gap_dt = increments.GAP_FACTOR * dt_m
        ref_w = self._bridged_reference(times)
        # body rate relative to Earth at each keyframe instant (+-10 ms), for omega x l
        a, b = np.searchsorted(mems.time_s, [times[0] - 0.1, times[-1] + 0.1])
        a = max(int(a) - 1, 0)
        rate_ib = increments.rate_at(mems.time_s[a:b + 1], mems.dtheta_rad[a:b + 1],
                                     (mems.time_s[a] - mems.time_s[a - 1]) if a > 0
                                     else first_dt, times, 0.01, gap_dt)
        we_kf, _ = problem.earth_terms_in_body(ref_w, meta, times)
        rate_b = rate_ib - we_kf
        on_ref = kf.on_reference[lo:hi + 1]
        rest = np.zeros(times.size, bool)
        if cfg.use_standstill:
            rimu = self._rimu.get()
            turned = (None if rimu is None else problem.rotation_in_window(
                rimu, ref_w, meta, times, cfg.standstill_margin_s))
            rest = on_ref & problem.at_rest(ref_w, times, cfg.standstill_speed_m_s,
                                            cfg.standstill_margin_s,
                                            cfg.standstill_max_turn_rad, turned,
                                            cfg.standstill_max_rotation_rad)
        out = {"times": times, "rest": rest, "on_ref": on_ref, "ref_w": ref_w,
               "rate_b": rate_b,
               "ref": problem.reference_at_keyframes(ref_w, meta, times, cfg, rate_b)}
        self._static_cache[key] = out
        return out

    def _split(self, st: dict, tau: float) -> dict:
        """The MEMS samples around a block (static inputs ``st``), their stamps moved by the
        time offset ``tau`` (s), split at its keyframe instants (memscal.nav.increments).
        Made anew by every pass: kept, the splits would be a second copy of the MEMS
        stream (~55 MB per hour at 200 Hz)."""
        mems = self._mems.get()
        gap_dt = increments.GAP_FACTOR * self._stream_spacing("mems", mems.time_s)
        # the samples around the chunk only: a shifted copy of the whole stream per chunk
        # would make a long log's cost quadratic
        a, b = np.searchsorted(mems.time_s, [st["times"][0] - tau - 1.0,
                                             st["times"][-1] - tau + 1.0])
        a, b = max(int(a) - 1, 0), min(int(b) + 1, mems.time_s.size)
        first_dt = (1.0 / self.meta.mems_rate_hz if a == 0
                    else float(mems.time_s[a] - mems.time_s[a - 1]))
        split = increments.split_at(mems.time_s[a:b] + tau, mems.dtheta_rad[a:b],
                                    mems.dvel_m_s[a:b], first_dt, st["times"], gap_dt)
        return {"split": split, "mems_ok": ~split.interval_has_gap()}

    def _bridged_reference(self, times: np.ndarray) -> ReferenceNav:
        """The reference around keyframe ``times`` with its outages filled by dead
        reckoning of the reference IMU, else of the MEMS corrected with the estimate so far
        (problem.fill_outages)."""
        ref = problem.window(self._ref.get(), times[0] - 3.0, times[-1] + 3.0)
        spacing = self._stream_spacing("reference", self._ref.get().time_s)
        if not outages(ref.time_s, spacing):
            return ref
        raw = self._mems.get()
        a, b = np.searchsorted(raw.time_s, [times[0] - 4.0, times[-1] + 4.0])
        a = max(int(a), 1)
        lin = self.lin
        dt = np.diff(raw.time_s[a - 1:b])
        mems = ImuSamples(raw.time_s[a:b] + lin.tau,
                          correct(raw.dtheta_rad[a:b], lin.bg, lin.kg, dt),
                          correct(raw.dvel_m_s[a:b], lin.ba, lin.ka, dt))
        rimu = self._rimu.get()
        imus = ([] if rimu is None else [(rimu, False)]) + [(mems, True)]
        return problem.fill_outages(ref, spacing, imus, self.meta)

    def _earth_inputs(self, st: dict, sp: dict, att_err: problem.AttitudeErrors | None
                      ) -> dict:
        """Per MEMS sample (of the split ``sp``) the Earth rate and Coriolis terms in body
        axes ('we_b', 'ac_b'), and the reference IMU's pseudo-samples, in the body axes of
        the reference attitude (att_err None) or of the estimate."""
        we_b, ac_b = problem.earth_terms_in_body(st["ref_w"], self.meta, sp["split"].time_s,
                                                 att_err)
        return {"we_b": we_b, "ac_b": ac_b, **self._reference_imu(st, att_err)}

    def _reference_imu(self, st: dict, att_err: problem.AttitudeErrors | None = None) -> dict:
        """The reference IMU preintegrated over exactly each interval between keyframe
        ``times``, as the MEMS would see it: pseudo-samples {'rimu_w', 'rimu_a', 'rimu_dt'}
        and 'rimu_ok' (it covers the interval without a gap); none without a reference
        IMU."""
        rimu = self._rimu.get()
        if rimu is None or not self.cfg.use_increments:
            return {}
        times, ref_w = st["times"], st["ref_w"]
        dth_r, dv_r, dt_r, idx_r, ok = problem.reference_imu_for_mems(
            rimu, ref_w, self.meta, times, att_err,
            self._stream_spacing("reference_imu", rimu.time_s))
        n_sub = max(1, min(self.cfg.imu_substeps, int(np.min(np.diff(idx_r)))))
        th_s, v_s, p_s, dt_s = interval_subdeltas(dth_r, dv_r, dt_r, idx_r, n_sub)
        th_s, v_s, p_s = fx.coriolis_precompensated(th_s, v_s, p_s, dt_s,
                                                    *self._earth_attitude(st, att_err))
        w, a, dt = fx.pseudo_samples(th_s, v_s, p_s, dt_s)
        return {"rimu_w": w, "rimu_a": a, "rimu_dt": dt, "rimu_ok": ok}

    def _measurements(self, kf: Epochs, ranges: list[tuple[int, int]], lin: _Lin) -> dict:
        """Everything the factors of the intervals of ``ranges`` (consecutive (lo, hi)
        pairs) need, under corrections lin: the corrected MEMS data preintegrated exactly
        per interval, block by block (each range cut into MEASURE_BLOCK intervals at most).
        Each block reads only the samples around it, and the streams' pages are released
        after it: a pass over the whole log holds one block's samples at a time, not the
        drive's."""
        t_start = time.perf_counter()
        statics, parts = [], []
        mapped = _MappedRows(ranges[-1][1] - ranges[0][0]) if len(ranges) > 1 else None
        for a, b in _blocks(ranges):
            st = self._static(kf, a, b)
            statics.append(st)
            part = self._block_measurements(st, a, b, lin)
            if mapped is not None:
                mapped.take(part)
            parts.append(part)
            self._release_streams()
        out = _joined_keyframes(statics)
        out.update(_joined(parts))
        if mapped is not None:
            out.update(mapped.joined())
        self.timings["preintegration"] += time.perf_counter() - t_start
        return out

    def _final_ranges(self, n_int: int) -> list[tuple[int, int]]:
        """The chunks of the streaming pass over intervals 0..n_int-1: the passes over the
        whole log read the log around the same blocks, whose static inputs are kept."""
        n = self.cfg.chunk_keyframes
        return [(a, min(a + n, n_int)) for a in range(0, n_int, n)]

    def _keyframe_reference(self, kf: Epochs) -> problem.ReferenceAtKeyframes:
        """The reference at every keyframe (problem.reference_at_keyframes), from the
        blocks' static inputs."""
        statics = []
        for a, b in _blocks(self._final_ranges(kf.size - 1)):
            statics.append(self._static(kf, a, b))
            self._release_streams()
        return _joined_keyframes(statics)["ref"]

    def reference_outages(self) -> list[tuple[float, float]]:
        """The reference stream's outages (memscal.nav.epochs.outages), read a block of
        samples at a time."""
        ref_t = self._ref.get().time_s
        spacing = self._stream_spacing("reference", ref_t)
        out: list[tuple[float, float]] = []
        step = 1 << 20
        for a in range(0, max(ref_t.size - 1, 0), step):
            out += outages(ref_t[a:a + step + 1], spacing)      # blocks share one sample
            release_pages(ref_t)
        return out

    def _release_streams(self) -> None:
        """Give the stream buffers' pages back to the kernel (memscal.graph.stream_buffer)."""
        for buf in (self._mems, self._ref, self._rimu):
            buf.release()

    def _block_measurements(self, st: dict, lo: int, hi: int, lin: _Lin) -> dict:
        """_measurements' per-interval outputs for one block lo..hi-1 (``st``: its static
        inputs, _static)."""
        entry = self._split(st, lin.tau)
        sp = entry["split"]
        rel, dt = sp.index, sp.dt_s
        if lin.drift.shape[0] >= hi:
            # drift estimate per sample (sample 0, the coning 'previous', takes interval lo)
            drift = np.repeat(lin.drift[lo:hi], np.diff(rel), axis=0)
            drift = np.vstack([drift[:1], drift])
            bg = lin.bg + drift[:, 3:]
            ba = lin.ba + drift[:, :3]
        else:
            bg, ba = lin.bg, lin.ba
        dth = correct(sp.dtheta_rad, bg, lin.kg, dt)
        dv = correct(sp.dvel_m_s, ba, lin.ka, dt)
        cs_th = np.cumsum(dth, axis=0)
        cs_dv = np.cumsum(dv, axis=0)
        theta_c = cs_th[rel[1:]] - cs_th[rel[:-1]]
        vel_c = cs_dv[rel[1:]] - cs_dv[rel[:-1]]
        cs_raw = np.cumsum(sp.dtheta_rad, axis=0)
        n_sub = max(1, min(self.cfg.imu_substeps, int(np.min(np.diff(rel)))))
        earth = self._earth_inputs(st, entry, lin.att_err)
        we_b, ac_b = earth["we_b"], earth["ac_b"]
        out = {"mems_ok": entry["mems_ok"],
               # the raw MEMS rotation of each interval (memscal.diagnose's axis map)
               "theta_raw": cs_raw[rel[1:]] - cs_raw[rel[:-1]]}
        out.update({k: v for k, v in earth.items() if k.startswith("rimu_")})
        # rates of change across each interval (corrected data, +-10 ms at its ends): what
        # a time offset of the stamps turns into an apparent bias
        gap_dt = increments.GAP_FACTOR * self._stream_spacing("mems", sp.time_s)
        ends = sp.time_s[rel]
        first = max(sp.dt_s[0], 1e-9)
        rates = increments.rate_at(sp.time_s, np.hstack([dth, dv]), first, ends, 0.01,
                                   gap_dt)          # both triads in one pass over the block
        w_ends, f_ends = rates[:, :3], rates[:, 3:]
        th_s, v_s, p_s, dt_s = interval_subdeltas(dth - we_b * dt[:, None],
                                                  dv - ac_b * dt[:, None], dt, rel, n_sub)
        phi, dvel, dpos, dtime = th_s[:, -1], v_s[:, -1], p_s[:, -1], dt_s.sum(axis=1)
        th_s, v_s, p_s = fx.coriolis_precompensated(
            th_s, v_s, p_s, dt_s, *self._earth_attitude(st, lin.att_err))
        w_sub, a_sub, dt_sub = fx.pseudo_samples(th_s, v_s, p_s, dt_s)
        maps = _matrix_maps(dth, dv, dt, rel, lin)
        out.update({"phi": phi, "dvel": dvel, "dpos": dpos, "dt": dtime,
                    "w_sub": w_sub, "a_sub": a_sub, "dt_sub": dt_sub,
                    "u_g": theta_c / dtime[:, None], "u_a": vel_c / dtime[:, None],
                    **maps,
                    "du_g": np.diff(w_ends, axis=0) / dtime[:, None],
                    "du_a": np.diff(f_ends, axis=0) / dtime[:, None],
                    "theta_c": theta_c, "vel_c": vel_c})
        return out

    def _earth_attitude(self, st: dict, att_err: problem.AttitudeErrors | None):
        """The MEMS attitude (body to ECEF), position and velocity (ECEF, m, m/s) at the
        start keyframe of each interval that the Earth terms were computed with (the
        reference's, or with ``att_err`` the estimate's, as in problem.earth_terms_in_body),
        and the interval's gravity (ECEF, m/s^2)."""
        refk = st["ref"]
        rot = refk.rot_be[:-1]
        if att_err is not None:
            eps_n = np.stack([np.interp(st["times"][:-1], att_err.time_s, att_err.eps_n[:, j])
                              for j in range(3)], axis=-1)
            eps_e = np.einsum("kij,kj->ki", refk.c_ne[:-1], eps_n)
            rot = transform.dcm_from_rotvec(-eps_e) @ rot
        return rot, refk.pos_e[:-1], refk.vel_e[:-1], refk.gravity_e[:-1]

    # --------------------------------------------------------------------------- factors
    def _factors(self, kf: Epochs, lo: int, hi: int, lin: _Lin, m: dict,
                 first: bool, u_prev: np.ndarray | None, d_all: np.ndarray,
                 init: gtsam.Values | None = None, lin_prev: _Lin | None = None,
                 consume: bool = False):
        """Factors and initial values for keyframes lo..hi (intervals lo..hi-1); with
        ``init``, the values start from it (biases reset to zero: their corrections are now
        in the data; ``consume``: in ``init`` itself, which the caller no longer needs, not
        in a copy). Returns (graph, values, kinds, u_prev); kinds[i] names factor i."""
        cfg, pr = self.cfg, self.prior
        graph = gtsam.NonlinearFactorGraph()
        values = (gtsam.Values() if init is None else init if consume
                  else gtsam.Values(init))
        kinds: list[str] = []

        def add(f, kind) -> int:
            graph.add(f)
            kinds.append(kind)
            return len(kinds) - 1            # the factor's index in this graph

        self._reference_factor_kf = {}

        ld = lin.as_dict()
        ld_prev = ld if lin_prev is None else lin_prev.as_dict()
        refk = m["ref"]
        n_kf = hi - lo + 1
        start = 0 if first else 1        # keyframe lo already exists unless first
        has_rimu = "rimu_w" in m
        for j in range(start, n_kf):
            k = lo + j
            if init is None:
                values.insert(fx.X(k), gtsam.Pose3(gtsam.Rot3(refk.rot_be[j]), refk.pos_e[j]))
                values.insert(fx.V(k), refk.vel_e[j])
        if cfg.reference_error_model == "augmented":
            self._augmented_reference_factors(lo, start, n_kf, m, first, values, add)
        else:
            self._reference_factors(lo, start, n_kf, m, first, init, values, add)
        self._standstill(lo, start, n_kf, m, values, first, init is not None, add)
        if cfg.vehicle is not None:
            self._vehicle_factors(lo, start, n_kf, m, lin, values, add)
        if first:
            if init is None:
                values.insert(fx.C_KEY, pr.mean.copy())
                if pr.mount_sigma_rad > 0:
                    values.insert(fx.M_KEY, np.zeros(3))
            for f in fx.calibration_prior(pr.mean, pr.sigma, pr.mount_sigma_rad):
                add(f, "calibration_prior")
            if has_rimu:
                if init is None or not values.exists(fx.RB_KEY):
                    values.insert(fx.RB_KEY, gtsam.imuBias.ConstantBias())
                add(fx.reference_bias_prior(cfg.reference.accel_bias_sigma_m_s2,
                                            cfg.reference.gyro_bias_sigma_rad_s),
                    "reference_imu_bias_prior")
        gm_ref = self._gauss_markov_reference()

        def rel(tau, dt):
            return 2.0 * dt / tau / max(1.0, tau / cfg.keyframe_dt_s)

        n_int = n_kf - 1
        for f in self._drift_factors(lo, n_int, ld, ld_prev, m, u_prev, d_all):
            add(f, "drift")
        # one call for all B(k) (a per-key insert or update of a bias costs ~100 us in the
        # bindings' overload resolution)
        zero_b = self._zero_biases(lo, lo + n_int)
        if init is None:
            values.insert(zero_b)
        else:
            values.update(zero_b)
        g_gtsam = fx.gtsam_gravity(refk.gravity_e, refk.pos_e)    # all keyframes at once
        for j in range(n_int):
            if j % MEASURE_BLOCK == 0:
                _release_pseudo(m)
            k = lo + j
            dt = m["dt"][j]
            if m["mems_ok"][j]:
                add(fx.imu_factor(k, m["w_sub"][j], m["a_sub"][j], m["dt_sub"][j],
                                  g_gtsam[j], pr.gyro_noise, pr.accel_noise,
                                  pr.integration_sigma), "imu")
            if not cfg.use_increments:
                continue
            if has_rimu:
                # also across a gap in the MEMS data: without the reference attitude it is
                # what carries the rotation from keyframe k to k+1 there
                if m["rimu_ok"][j]:
                    add(fx.reference_imu_factor(k, m["rimu_w"][j], m["rimu_a"][j],
                                                m["rimu_dt"][j], g_gtsam[j],
                                                cfg.reference.gyro_noise_rad_sqrt_s,
                                                cfg.reference.accel_noise_m_s_sqrt_s,
                                                pr.integration_sigma), "increments")
            elif (not gm_ref and m["mems_ok"][j] and m["on_ref"][j]
                  and m["on_ref"][j + 1]):
                # derived from the reference attitude and velocity: relative error of a
                # Gauss-Markov error with correlation time tau over dt (the covariances
                # at hand are inflated by tau / keyframe_dt)
                add(fx.relative_pose_factor(k, refk.rot_be[j], refk.pos_e[j],
                                            refk.rot_be[j + 1], refk.pos_e[j + 1],
                                            refk.att_cov_b[j] * rel(cfg.reference.att.tau_s, dt)
                                            + np.eye(3) * 1e-14,
                                            refk.pos_cov_b[j] * rel(cfg.reference.pos.tau_s, dt)
                                            + np.eye(3) * 1e-8),
                    "increments")
                add(fx.velocity_change_factor(k, refk.vel_e[j + 1] - refk.vel_e[j],
                                              refk.vel_cov_e[j] * rel(cfg.reference.vel.tau_s,
                                                                      dt)
                                              + np.eye(3) * 1e-10),
                    "increments")
        _release_pseudo(m)
        return graph, values, kinds, _interval(m, n_int - 1)

    def _drift_factors(self, lo: int, n_int: int, ld: dict, ld_prev: dict, m: dict,
                       u_prev: np.ndarray | None, d_all: np.ndarray) -> list:
        """The drift's Gauss-Markov factors of intervals lo..lo+n_int-1 under the prior's
        drift model (fx.drift_factors), made MEASURE_BLOCK intervals at a time (its
        per-interval blocks on C, held for the whole log at once, were ~2.5 kB per
        interval)."""
        phi_a, phi_g, q = drift_process(self.prior, m["dt"], lo)
        iv = {k: m[k] for k in _INTERVAL_KEYS}
        out = []
        for a in range(0, n_int, MEASURE_BLOCK):
            b, k0 = min(a + MEASURE_BLOCK, n_int), lo + a
            d_prev = np.vstack([d_all[k0 - 1:k0] if k0 > 0 else np.zeros((1, 6)),
                                d_all[k0:lo + b - 1]])
            out += fx.drift_factors(k0, ld, ld_prev if a == 0 else ld, phi_a[a:b],
                                    phi_g[a:b], q[a:b], {k: v[a:b] for k, v in iv.items()},
                                    u_prev if a == 0 else {k: v[a - 1] for k, v in iv.items()},
                                    d_all[k0:lo + b], d_prev)
        return out

    def _zero_biases(self, lo: int, hi: int) -> gtsam.Values:
        """Values holding B(lo) .. B(hi-1) at zero. Each bias is made once, as the chunks
        come (inserting one costs ~90 us in the bindings' overload resolution), and all of
        them are kept for the passes over the whole log."""
        zero = gtsam.imuBias.ConstantBias()
        made = self._zero_bias_count
        if lo == made:
            new = gtsam.Values()
            for k in range(lo, hi):
                new.insert(fx.B(k), zero)
            self._zero_bias_values.insert(new)
            self._zero_bias_count = hi
            return new
        if lo == 0 and hi == made:
            return self._zero_bias_values
        out = gtsam.Values()
        for k in range(lo, hi):
            out.insert(fx.B(k), zero)
        return out

    def _gauss_markov_reference(self) -> bool:
        """Gauss-Markov reference factors (differenced, or with the error as a variable:
        "augmented"); without the increment information (``use_increments`` off) only
        absolute, inflated ones remain."""
        return (self.cfg.reference_error_model in ("gauss_markov", "augmented")
                and self.cfg.use_increments)

    def _augmented_reference_factors(self, lo: int, start: int, n_kf: int, m: dict,
                                     first: bool, values: gtsam.Values, add) -> None:
        """Reference errors as a Gauss-Markov part g (variables EA, EP, EV per reference
        keyframe: stationary prior at the first, ``g_j - phi g_i`` over the time between
        consecutive ones) plus a white part in each keyframe's observation. Exact for the
        sum of both, which differencing is not (it makes the white part a random walk);
        what the adapted model (memscal.graph.reference_fit) is solved with."""
        cfg, refk = self.cfg, m["ref"]
        use_att = cfg.attitude_used("rimu_w" in m)
        if first:
            self._prev_ref = None
        prev = self._prev_ref
        eye = np.eye(3)
        fams = {f: (used, key, cov, cfg.reference.family(f))
                for f, used, key, cov in (("att", use_att, fx.EA, refk.att_cov_e),
                                          ("pos", cfg.use_position, fx.EP, refk.pos_cov_e),
                                          ("vel", cfg.use_velocity, fx.EV, refk.vel_cov_e))}
        for j in range(start, n_kf):
            if not m["on_ref"][j] or lo + j in self.rejected:
                continue
            k, t = lo + j, float(m["times"][j])
            white = {}
            for f, (used, key, cov, fm) in fams.items():
                if not used:
                    continue
                if not values.exists(key(k)):
                    values.insert(key(k), np.zeros(3))
                # a Gauss-Markov part of at least 1 % of the reported sigma keeps it defined
                gm = max(fm.gm_scale, 0.01) ** 2 * cov[j]
                white[f] = fx.whitening(fm.white_scale**2 * cov[j] + fm.floor**2 * eye)
                if prev is None:
                    add(fx.gauss_markov_start(key(k), fx.whitening(gm)), "reference_error_gm")
                else:
                    phi = float(np.exp(-(t - prev["t"]) / max(fm.tau_s, 1e-9)))
                    add(fx.gauss_markov_step(key(prev["k"]), key(k), phi,
                                             fx.whitening((1.0 - phi**2) * gm + 1e-30 * eye)),
                        "reference_error_gm")
            if use_att or cfg.use_position:
                key = fx.X(k)
                xhat = (values.atPose3(key) if values.exists(key) else
                        gtsam.Pose3(gtsam.Rot3(refk.rot_be[j]), refk.pos_e[j]))
                self._reference_factor_kf[add(fx.reference_pose_observation(
                    k, xhat, refk.rot_be[j], refk.pos_e[j], white.get("att", eye),
                    white.get("pos", eye), use_att, cfg.use_position, self._arm_mems()),
                    "reference_pose")] = k
            if cfg.use_velocity:
                self._reference_factor_kf[add(fx.reference_velocity_observation(
                    k, refk.vel_e[j], white["vel"]), "reference_velocity")] = k
            prev = {"k": k, "t": t}
        self._prev_ref = prev

    def _arm_mems(self) -> np.ndarray | None:
        """The MEMS relative to the reference point in MEMS axes, m (the lever arm the
        reference position factors turn with the smoother's attitude); None without one."""
        arm = np.asarray(self.meta.lever_arm_m, float)
        if not np.any(arm != 0.0):
            return None
        return transform.euler_to_dcm(*self.meta.mounting_rpy_rad).T @ arm

    def _reference_factors(self, lo: int, start: int, n_kf: int, m: dict, first: bool,
                           init: gtsam.Values | None, values: gtsam.Values, add) -> None:
        """The reference's attitude, position and velocity at the keyframes of this chunk
        that sit on reference samples. Gauss-Markov model: the first such keyframe of the
        log gets the stationary prior, every later one the differenced factor from the
        previous one (over the time between them, so an outage is spanned by the error
        model, never by interpolated data). Inflated model: an absolute factor each."""
        cfg, refk = self.cfg, m["ref"]
        use_att = cfg.attitude_used("rimu_w" in m)
        gm_ref = self._gauss_markov_reference()
        kdt = cfg.keyframe_dt_s
        arm_b = self._arm_mems()
        if first:
            self._prev_ref = None
        prev = self._prev_ref
        js = [j for j in range(start, n_kf) if m["on_ref"][j] and lo + j not in self.rejected]
        heres = [{"k": lo + j, "t": float(m["times"][j]), "rot": refk.rot_be[j],
                  "pos": refk.pos_e[j], "vel": refk.vel_e[j]} for j in js]
        prevs = [prev, *heres[:-1]]
        steps = [i for i, p in enumerate(prevs[:len(heres)]) if gm_ref and p is not None]
        step_of = {i: n for n, i in enumerate(steps)}
        if steps:
            # the differenced steps' covariances, whitened all at once
            jj = np.array([js[i] for i in steps])
            dt = np.array([heres[i]["t"] - prevs[i]["t"] for i in steps])
            pa, pp, pv = (np.exp(-dt / cfg.reference.family(f).tau_s)
                          for f in ("att", "pos", "vel"))
            ma, mp, mv = (cfg.reference.family(f) for f in ("att", "pos", "vel"))
            w_att = fx.whitening(_differenced_cov(pa, refk.att_cov_e[jj], ma))
            w_pos = fx.whitening(_differenced_cov(pp, refk.pos_cov_e[jj], mp))
            w_vel = fx.whitening(_differenced_cov(pv, refk.vel_cov_e[jj], mv))

        # the linearization point: the poses of the last solution, else the reference's
        base = init if init is not None else values
        lin_point = base

        def xhat(d):
            nonlocal lin_point
            key = fx.X(d["k"])
            if lin_point.exists(key):
                return lin_point.atPose3(key)
            pose = gtsam.Pose3(gtsam.Rot3(d["rot"]), d["pos"])
            if lin_point is base:
                lin_point = gtsam.Values(base)
            lin_point.insert(key, pose)
            return pose

        pose_gm = {}
        if steps and (use_att or cfg.use_position):
            pair = [(prevs[i], heres[i]) for i in steps]
            mat_i = np.array([xhat(p).matrix() for p, _ in pair])
            mat_j = np.array([xhat(h).matrix() for _, h in pair])
            pose_gm = dict(zip(steps, fx.reference_pose_gm_factors(
                [p["k"] for p, _ in pair], [h["k"] for _, h in pair],
                mat_i[:, :3, :3], mat_i[:, :3, 3], mat_j[:, :3, :3], mat_j[:, :3, 3],
                np.array([p["rot"] for p, _ in pair]), np.array([p["pos"] for p, _ in pair]),
                np.array([h["rot"] for _, h in pair]), np.array([h["pos"] for _, h in pair]),
                pa, pp, w_att, w_pos, lin_point, use_att, cfg.use_position, arm_b),
                strict=True))

        for i, (j, here) in enumerate(zip(js, heres, strict=True)):
            k, prev = here["k"], prevs[i]
            if i in step_of:
                n = step_of[i]
                if use_att or cfg.use_position:
                    self._reference_factor_kf[add(pose_gm[i], "reference_pose")] = k
                if cfg.use_velocity:
                    arm_v = None if arm_b is None else (
                        xhat(here), here["rot"], np.cross(m["rate_b"][j], arm_b))
                    self._reference_factor_kf[add(fx.reference_velocity_gm_factor(
                        prev["k"], prev["vel"], here["vel"], pv[n], w_vel[n], k_next=k,
                        arm_velocity=arm_v), "reference_velocity")] = k
            else:
                # stationary prior of the first keyframe, or (inflated model) every keyframe
                f_att, f_pos, f_vel = (_absolute_scale(gm_ref, cfg.reference.family(f),
                                                       kdt) for f in ("att", "pos", "vel"))
                if use_att or cfg.use_position:
                    att = refk.att_cov_b[j] * f_att if use_att else np.eye(3) * 1e4
                    pos = refk.pos_cov_b[j] * f_pos if cfg.use_position else np.eye(3) * 1e12
                    self._reference_factor_kf[add(fx.pose_prior(
                        k, refk.rot_be[j], refk.pos_e[j], att, pos), "reference_pose")] = k
                if cfg.use_velocity:
                    self._reference_factor_kf[add(fx.velocity_prior(
                        k, refk.vel_e[j], refk.vel_cov_e[j] * f_vel), "reference_velocity")] = k
        prev = heres[-1] if heres else prev
        self._prev_ref = prev

    def _standstill(self, lo: int, start: int, n_kf: int, m: dict, values: gtsam.Values,
                    first: bool, rebuilt: bool, add) -> None:
        """Standstill factors of keyframes lo+start .. lo+n_kf-1 at rest (m['rest']): one
        anchor pose S per stretch (its first keyframe names it), zero velocity. ``rebuilt``:
        the values come from an earlier graph, whose anchors this one may not have. Records
        each stretch's factor indices in this graph (the report's chi2 per stretch)."""
        cfg, refk = self.cfg, m["ref"]
        if first:
            self._run_of, self._standstill_factors = {}, {}
        if not cfg.use_standstill:
            return
        for j in range(start, n_kf):
            k = lo + j
            if not m["rest"][j]:
                continue
            run = self._run_of.get(k - 1, k)
            self._run_of[k] = run
            if run == k and not values.exists(fx.S(k)):
                values.insert(fx.S(k), gtsam.Pose3(gtsam.Rot3(refk.rot_be[j]), refk.pos_e[j]))
            c_nb = refk.rot_be[j].T @ refk.c_ne[j]
            self._standstill_factors.setdefault(run, []).extend([
                add(fx.standstill_pose_factor(k, run, c_nb, cfg.standstill_yaw_jitter_rad,
                                              cfg.standstill_tilt_jitter_rad,
                                              cfg.standstill_position_jitter_m), "standstill"),
                add(fx.standstill_velocity_factor(k, cfg.standstill_velocity_sigma_m_s),
                    "standstill")])
        if rebuilt:
            used = {fx.S(r) for r in self._run_of.values()}
            for key in list(values.keys()):
                if gtsam.Symbol(key).chr() == ord("s") and key not in used:
                    values.erase(key)   # would be left unconstrained

    def _vehicle_factors(self, lo: int, start: int, n_kf: int, m: dict, lin: _Lin,
                         values: gtsam.Values, add) -> None:
        """A car's non-holonomic constraints (memscal.vehicle) at keyframes lo+start ..
        lo+n_kf-1, linearized at the values, with the sigma the tuning left
        (``self.nhc_scale``); the body rate is the raw MEMS rate less the estimated bias."""
        cfg, meta = self.cfg, self.meta
        c_vm = transform.euler_to_dcm(*meta.mounting_rpy_rad)
        point = np.zeros(3) if cfg.nhc_point_m is None else np.asarray(cfg.nhc_point_m, float)
        arm_m = c_vm.T @ (np.asarray(meta.lever_arm_m, float) - point)
        sigma = cfg.nhc_sigma_m_s * self.nhc_scale
        for j in range(start, n_kf):
            k = lo + j
            add(fx.nonholonomic_factor(k, values.atPose3(fx.X(k)), values.atVector(fx.V(k)),
                                       c_vm, m["rate_b"][j] - lin.bg, arm_m, sigma), "vehicle")

    def _tune_vehicle(self, solved: tuple, sigma, history) -> tuple:
        """The NHC sigma scaled by sqrt(chi2/dim) of the vehicle factors while that is above
        quality's warn limit (slip and suspension larger than assumed), never below the
        configured sigma, up to VEHICLE_TUNING_ROUNDS re-solves; ``solved`` as in
        _estimate_lever_arm."""
        from memscal.graph.result import _residuals

        for _ in range(VEHICLE_TUNING_ROUNDS):
            est, _, graph, kinds, _, lin, c_lin = solved
            r = _residuals(graph, est, kinds).get("vehicle")
            if r is None or r["chi2_per_dim"] <= VEHICLE_RETUNE_CHI2_PER_DIM:
                break
            self.nhc_scale *= float(np.sqrt(r["chi2_per_dim"]))
            solved = self._relinearize(est, lin, c_lin, sigma, history, 0)
        return solved

    # --------------------------------------------------------------------------- solving
    def step(self, final: bool = False) -> PartialEstimate | None:
        """Eliminate every complete chunk of keyframes (memscal.graph.elimination); returns the
        new partial estimate."""
        kf = self._keyframes(final)
        if kf is None:
            return None
        n_int = kf.size - 1
        if self.elim is None:
            # the chunks' factors are linearized once, at the values they bring (the
            # reference's poses; attitude within ~1e-4 rad): the final full relinearization
            # makes the result exact
            self.elim = ChunkedElimination()
            self.theta = gtsam.Values()
            self.kinds: list[str] = []
        chunk = self.cfg.chunk_keyframes
        est = None
        while self.k_done < n_int and (final or n_int - self.k_done >= chunk):
            lo, hi = self.k_done, min(self.k_done + chunk, n_int)
            self.kf = kf
            # each chunk is preintegrated with the estimate so far (the first with the prior)
            lin_prev = self._chunk_lins[-1][2] if self._chunk_lins else None
            if self.cfg.relinearize_chunks and self.partials:
                last = self.partials[-1].calibration
                self.lin = _Lin.from_c(last, np.zeros((0, 6)))
            m = self._measurements(kf, [(lo, hi)], self.lin)
            self._chunk_lins.append((lo, hi, self.lin))
            u_prev = None if lo == 0 else _interval_of_row(self._u_chunks[-1][-1])
            self._u_chunks.append(_interval_rows(m))
            d_all = np.zeros((hi, 6))
            graph, values, kinds, _ = self._factors(kf, lo, hi, self.lin, m, lo == 0, u_prev,
                                                    d_all, lin_prev=lin_prev)
            t0 = time.perf_counter()
            self.theta.insert(values)
            self.elim.add(graph.linearize(self.theta), self._carried_while_streaming(hi))
            self.kinds += kinds
            self.k_done = hi
            self._chunks_done += 1
            delta, cov_of = self.elim.separator()
            c = self.theta.atVector(fx.C_KEY) + delta.at(fx.C_KEY)
            est = PartialEstimate(float(kf.time_s[hi]), hi + 1, c,
                                  np.sqrt(np.diag(cov_of(fx.C_KEY))))
            self.partials.append(est)
            self.timings["elimination"] += time.perf_counter() - t0
            frac = None
            if self.expected_end_s:
                frac = min(1.0, (kf.time_s[hi] - kf.time_s[0]) /
                           max(self.expected_end_s - kf.time_s[0], 1e-9))
            self.progress("smoothing", 0.8 * frac if frac is not None else 0.0, est)
        return est

    def _carried_while_streaming(self, hi: int) -> Callable[[int], bool]:
        """Which variables the next chunk's factors may still use, after keyframes ..hi:
        the globals, keyframes hi-1 and hi (the drift factor of interval hi joins B(hi-1)
        and B(hi)), the last keyframe on the reference (the next reference factor is
        differenced from it, across any outage) and the anchor of a standstill that goes
        on. ChunkedElimination refuses a later factor on anything else."""
        prev = None if self._prev_ref is None else self._prev_ref["k"]
        run = self._run_of.get(hi)
        anchor = None if run is None else fx.S(run)

        def keep(key: int) -> bool:
            k = keyframe_of(key)
            return k is None or k >= hi - 1 or k == prev or key == anchor
        return keep

    def _full_graph(self, lin: _Lin, init: gtsam.Values | None = None, m: dict | None = None,
                    consume: bool = False):
        """The whole graph under corrections lin (one linearization of the data; ``m``:
        its measurements, where already made under lin; ``init``, ``consume``: as in
        _factors)."""
        kf = self.kf
        n_int = kf.size - 1
        if m is None:
            m = self._measurements(kf, self._final_ranges(n_int), lin)
        graph, values, kinds, _ = self._factors(kf, 0, n_int, lin, m, True, None,
                                                lin.drift if lin.drift.shape[0] == n_int
                                                else np.zeros((n_int, 6)), init,
                                                consume=consume)
        return graph, values, kinds, m

    def _solve(self, graph, values):
        """Optimize; returns (estimate, function giving the marginal covariance of a global
        variable or of the last variable of each kind, _last_of_each_kind). Gauss-Newton,
        each step a chunked QR elimination (memscal.graph.elimination), until a step moves
        the calibration by less than GAUSS_NEWTON_SIGMA of its sigmas (the start, the
        streaming pass's solution preintegrated anew, is within a few hundredths of
        them)."""
        n = self.cfg.chunk_keyframes
        probes = _last_of_each_kind(values)
        if self.cfg.final_solver != "lm":
            plan = chunk_plan((graph.at(i).keys() for i in range(graph.size())), n)
            est = values
            self.gauss_newton = []        # each step's move of C, in its sigmas (history)
            for _ in range(GAUSS_NEWTON_STEPS):
                delta, cov_of = solve_linear(graph, n, plan, probes, values=est)
                est = est.retract(delta)
                sigma = np.sqrt(np.diag(cov_of(fx.C_KEY)))
                self.gauss_newton.append(float(np.max(np.abs(delta.at(fx.C_KEY)) / sigma)))
                if self.gauss_newton[-1] < GAUSS_NEWTON_SIGMA:
                    break
            return est, cov_of
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(50)
        params.setRelativeErrorTol(1e-10)
        params.setAbsoluteErrorTol(1e-12)
        # QR: Cholesky (also in gtsam.Marginals) meets indeterminate systems here
        params.setLinearSolverType("MULTIFRONTAL_QR")
        est = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()

        return est, solve_linear(graph, n, marginal_keys=probes, values=est)[1]

    def _drift_series(self, est, lins: list[tuple[int, int, _Lin]], iv: dict) -> np.ndarray:
        """d(k) = (I + K^) B(k) - (b - b^) - (K - K^) u(k) - (tau - tau^) (I + K^) du(k)
        + d^(k) per interval, (K, 6) [accel, gyro], with the corrections (lo, hi, lin) each
        interval was built with; ``iv``: the intervals' rates of change and matrix maps
        ('du_a', 'du_g', 'm_aa', 'm_ag', 'm_gg', as in a pass's measurements)."""
        c = est.atVector(fx.C_KEY)
        n_int = iv["du_a"].shape[0]
        bias = np.array([est.atConstantBias(fx.B(k)).vector() for k in range(n_int)])
        ka, kg = c[fx.SL_KA].reshape(3, 3), c[fx.SL_KG].reshape(3, 3)
        out = np.empty((n_int, 6))
        tau = float(c[fx.SL_TAU][0])
        for lo, hi, lin in lins:
            d_old = lin.drift[lo:hi] if lin.drift.shape[0] >= hi else np.zeros((hi - lo, 6))
            b = bias[lo:hi]
            t_a, t_g = np.eye(3) + lin.ka, np.eye(3) + lin.kg
            m_aa, m_ag, m_gg = (iv[k][lo:hi] for k in _MAPS)
            out[lo:hi, :3] = (b[:, :3] @ t_a.T - (c[fx.SL_BA] - lin.ba)
                              - m_aa @ (ka - lin.ka).ravel() - m_ag @ (kg - lin.kg).ravel()
                              - (tau - lin.tau) * iv["du_a"][lo:hi] @ t_a.T + d_old[:, :3])
            out[lo:hi, 3:] = (b[:, 3:] @ t_g.T - (c[fx.SL_BG] - lin.bg)
                              - m_gg @ (kg - lin.kg).ravel()
                              - (tau - lin.tau) * iv["du_g"][lo:hi] @ t_g.T + d_old[:, 3:])
        return out

    def _attitude_errors(self, est, refk: problem.ReferenceAtKeyframes | None = None
                         ) -> problem.AttitudeErrors:
        """The reference's attitude error at every keyframe under estimate ``est``:
        Log(R_ref R^T) (an ECEF rotation vector, rad) in NED axes; ``refk``: the reference
        at every keyframe, where at hand (a pass's measurements)."""
        kf = self.kf
        refk = self._keyframe_reference(kf) if refk is None else refk
        eps = np.zeros((kf.size, 3))
        ks = np.array([k for k in range(kf.size) if est.exists(fx.X(k))], int)
        if ks.size:
            r = np.array([est.atPose3(fx.X(int(k))).rotation().matrix() for k in ks])
            eps[ks] = transform.dcm_to_rotvec(refk.rot_be[ks] @ np.swapaxes(r, -1, -2))
        return problem.AttitudeErrors(kf.time_s.copy(),
                                      np.einsum("kji,kj->ki", refk.c_ne, eps))

    def _drift_model(self) -> dict:
        """The MEMS drift model in use: Gauss-Markov sigma (accel m/s^2, gyro rad/s) and tau
        per axis."""
        pr = self.prior
        return {"accel_sigma_m_s2": pr.gm_sigma[:3].tolist(),
                "gyro_sigma_rad_s": pr.gm_sigma[3:].tolist(),
                "accel_tau_s": (1.0 / pr.gm_a_accel).tolist(),
                "gyro_tau_s": (1.0 / pr.gm_a_gyro).tolist(),
                "from_defaults": list(self.prior.gm_from_defaults)}

    def _fit_drift(self, est, lin: _Lin) -> bool:
        """The drift model of each triad whose prior drift came from the defaults, by
        maximum likelihood (memscal.graph.drift_fit) on the graph linearized at ``est``;
        True where one changed. Each search is recorded in self.drift_search."""
        pr = self.prior
        span_s = float(self.kf.time_s[-1] - self.kf.time_s[0])
        changed = False
        n_int = self.kf.size - 1
        m = self._measurements(self.kf, self._final_ranges(n_int), lin)
        # everything but the drift factors is linearized once: only those change
        graph, _, kinds, _ = self._full_graph(lin, init=est, m=m)
        fixed = gtsam.NonlinearFactorGraph()
        for i, kind in enumerate(kinds):
            if kind != "drift":
                fixed.add(graph.at(i))
        del graph
        linear_fixed = fixed.linearize(est)
        ld = lin.as_dict()
        d_all = lin.drift if lin.drift.shape[0] == n_int else np.zeros((n_int, 6))
        ordering: list = []      # the graph's structure is the same at every point: one COLAMD
        for name, sl, a_attr, from_default in (("accel", slice(0, 3), "gm_a_accel",
                                                pr.gm_from_defaults[0]),
                                               ("gyro", slice(3, 6), "gm_a_gyro",
                                                pr.gm_from_defaults[1])):
            if not from_default:
                continue
            sigma0, a0 = pr.gm_sigma.copy(), getattr(pr, a_attr).copy()
            tau0 = float(1.0 / np.max(a0))

            def evaluate(log2_s, log2_tau, sl=sl, a_attr=a_attr, sigma0=sigma0):
                pr.gm_sigma = sigma0.copy()
                pr.gm_sigma[sl] *= 2.0 ** log2_s
                setattr(pr, a_attr, np.full(3, 2.0 ** -log2_tau))
                gfg = gtsam.GaussianFactorGraph()
                gfg.push_back(linear_fixed)
                for f in self._drift_factors(0, n_int, ld, ld, m, None, d_all):
                    gfg.push_back(f.linearize(est))
                if not ordering:
                    ordering.append(gtsam.Ordering.ColamdGaussianFactorGraph(gfg))
                q = drift_process(pr, m["dt"], 0)[2]
                return (drift_fit.neg2_log_likelihood(gfg, ordering[0])
                        + drift_fit.process_log_det(q[:, sl]))

            t0 = time.perf_counter()
            cache: dict = {}

            def cached(log2_s, log2_tau, evaluate=evaluate, cache=cache):
                key = (round(log2_s, 6), round(log2_tau, 6))
                if key not in cache:
                    cache[key] = evaluate(*key)
                return cache[key]

            tau_bounds = (np.log2(10.0 * self.cfg.keyframe_dt_s), np.log2(max(span_s, tau0)))
            start = (0.0, round(float(np.log2(tau0)), 6))
            box = (drift_fit.SIGMA_RANGE, tau_bounds)
            found, best, _ = drift_fit.pattern_search(cached, start, box, steps=(1.0, 0.5))
            gain = cache[start] - best
            use = (gain >= drift_fit.LIKELIHOOD_GAIN_MIN
                   and drift_fit.interior(found, box, 0.5)
                   and drift_fit.tau_bounded_below(cached, found, best, box))
            ls, lt = 0.0, start[1]
            if use:
                lo_s, hi_s = drift_fit.SIGMA_RANGE
                lt = found[1]
                ls = drift_fit.profile_sigma([(g, cached(g, lt))
                                              for g in np.arange(lo_s, hi_s + 0.5)])
            pr.gm_sigma = sigma0.copy()       # evaluate() leaves its last model behind
            pr.gm_sigma[sl] *= 2.0 ** ls
            setattr(pr, a_attr, np.full(3, 2.0 ** -lt) if use else a0)
            changed |= use
            self.drift_search.append({
                "triad": name, "used": bool(use), "likelihood_gain": float(gain),
                "maximum": {"sigma_factor": float(2.0 ** found[0]),
                            "tau_s": float(2.0 ** found[1])},
                "sigma_factor": float(2.0 ** ls), "tau_s": float(2.0 ** lt),
                "evaluations": [{"sigma_factor": 2.0 ** k[0], "tau_s": 2.0 ** k[1],
                                 "neg2_log_likelihood_change": v - cache[start]}
                                for k, v in cache.items()],
                "seconds": time.perf_counter() - t0})
        return changed

    def _adapt_noise(self, graph, est, kinds, m: dict, draws, rnd: int, how: str) -> float:
        """One EM round for the MEMS white noise densities that came from the defaults:
        the IMU factors' covariance is, to first order, sigma_g^2 Q_g + sigma_a^2 Q_a + Q_int
        (gtsam's preintegration propagates the noises linearly), and each variance component
        moves to theta_j E[r^T S^-1 Q_j S^-1 r] / tr(S^-1 Q_j) summed over the factors
        (Foerstner's variance-component estimate; E[r r^T] the residuals' plus the posterior
        draws' spread, as for the reference families). Returns the largest relative change
        of a density."""
        pr = self.prior
        idx = [i for i, kind in enumerate(kinds) if kind == "imu"]
        if not idx:
            return 0.0
        shifted = [est.retract(d) for d in draws]
        g = m["ref"].gravity_e
        num, den = np.zeros(2), np.zeros(2)
        for n, i in enumerate(idx):
            if n % MEASURE_BLOCK == 0:
                _release_pseudo(m)
            f = graph.at(i)
            j = gtsam.Symbol(f.keys()[0]).index()
            r0 = np.asarray(f.unwhitenedError(est))
            second = np.outer(r0, r0)
            for v in shifted:
                dr = np.asarray(f.unwhitenedError(v)) - r0
                second += np.outer(dr, dr) / len(shifted)
            s_inv = np.linalg.inv(f.preintegratedMeasurements().preintMeasCov())
            for c, (gn, an) in enumerate(((pr.gyro_noise, 1e-12), (1e-12, pr.accel_noise))):
                q = fx.imu_factor(j, m["w_sub"][j], m["a_sub"][j], m["dt_sub"][j], g[j], gn,
                                  an, 1e-12).preintegratedMeasurements().preintMeasCov()
                sq = s_inv @ q
                num[c] += float(np.sum((sq @ s_inv) * second))
                den[c] += float(np.trace(sq))
        moved = 0.0
        fit = {}
        for c, (attr, from_default) in enumerate((("gyro_noise", pr.noise_from_defaults[0]),
                                                  ("accel_noise", pr.noise_from_defaults[1]))):
            if not from_default or den[c] <= 0:
                continue
            old = getattr(pr, attr)
            new = reference_fit.step(old, old * float(np.sqrt(max(num[c] / den[c], 1e-12))))
            setattr(pr, attr, new)
            fit[attr] = {"scale": float(num[c] / den[c]), "density": new}
            moved = max(moved, abs(new - old) / max(new, old))
        self.noise_rounds.append({"round": rnd + 1, "fits": fit, "model_change": moved,
                                  "moments_from": how})
        return moved

    def _contradicted(self, graph, est, kinds) -> str | None:
        """Why the data contradict the assumed reference error model (a reference family's
        chi2/dim below memscal.quality's pessimistic limit or above
        reference_fit.ADAPT_ABOVE_CHI2_PER_DIM), or None."""
        from memscal import quality
        from memscal.graph.result import _residuals

        for name, r in _residuals(graph, est, kinds).items():
            if name not in quality.REFERENCE_FAMILIES or r["dim"] < quality.MIN_DIM:
                continue
            if not (quality.PESSIMISTIC_CHI2_PER_DIM <= r["chi2_per_dim"]
                    <= reference_fit.ADAPT_ABOVE_CHI2_PER_DIM):
                return f"{name} chi2/dim {r['chi2_per_dim']:.2f} under the assumed model"
        return None

    def _outliers(self, graph, est, kinds) -> dict[int, dict]:
        """Keyframes whose reference factors fail the outlier gate (OUTLIER_CHI2_PER_DIM)."""
        found: dict[int, dict] = {}
        t = self.kf.time_s
        for family in ("reference_pose", "reference_velocity"):
            idx = [i for i, kd in enumerate(kinds)
                   if kd == family and i in self._reference_factor_kf]
            if not idx:
                continue
            chi2 = np.array([2.0 * graph.at(i).error(est) for i in idx])
            dim = np.array([graph.at(i).dim() for i in idx], float)
            scale = max(1.0, float(np.median(chi2 / dim)))
            over = chi2 / (OUTLIER_CHI2_PER_DIM * scale * dim)
            bad = np.flatnonzero(over > 1.0)
            if bad.size == 0 or bad.size > MAX_OUTLIER_FRACTION * len(idx):
                continue
            for b in bad[over[bad] >= over[bad].max() / OUTLIER_SPREAD]:
                k = self._reference_factor_kf[idx[b]]
                found.setdefault(k, {"time_s": float(t[k]), "factor": family,
                                     "chi2": float(chi2[b]), "dim": int(dim[b]),
                                     "family_median_chi2_per_dim": scale})
        return found

    def _reject_outliers(self, solved: tuple, sigma, history) -> tuple:
        """Reference keyframes failing the gate leave the reference factors and the log is
        solved again, until none fails (OUTLIER_ROUNDS at most); ``solved`` as in
        _estimate_lever_arm."""
        for _ in range(OUTLIER_ROUNDS):
            est, _, graph, kinds, _, lin, c_lin = solved
            found = self._outliers(graph, est, kinds)
            if not found:
                break
            self.rejected.update(found)
            solved = self._relinearize(est, lin, c_lin, sigma, history, 0)
        return solved

    def _estimate_lever_arm(self, solved: tuple, sigma, history, rnd) -> tuple:
        """Outer rounds for the lever arm: its fit to the velocity changes of the keyframe
        intervals (memscal.graph.result.lever_arm_fit: ``Delta[R (omega x dl)]``) moves the
        arm, the reference is moved to the sensor again and the log re-solved, until the
        correction is within LEVER_ARM_CONVERGENCE of its own sigmas (Mahalanobis length)
        or after LEVER_ARM_ROUNDS. The sigma is the last fit's: conditional on the
        calibration, whose biases and matrices the turns' omega x l pattern does not mimic.
        ``solved``: (est, cov_of, graph, kinds, m, lin, c_lin) of the last pass; returns
        the same of the final one."""
        from memscal.graph.result import lever_arm_fit

        m = solved[4]
        declared = np.asarray(self.meta.lever_arm_m, float).copy()
        rounds, cov = [], None
        for i in range(LEVER_ARM_ROUNDS + 1):
            # the fit is to the reference velocities: none without them
            fit = lever_arm_fit(self.meta, m, solved[0]) if self.cfg.use_velocity else None
            if fit is None:
                break
            dl = np.asarray(fit["error_reference_axes_m"])
            cov = np.asarray(fit["covariance_reference_axes_m2"])
            z = float(np.sqrt(dl @ np.linalg.solve(cov, dl)))
            rounds.append({"round": i + 1, "correction_m": dl.tolist(),
                           "sigma_m": np.sqrt(np.diag(cov)).tolist(), "mahalanobis": z})
            if z < LEVER_ARM_CONVERGENCE or i == LEVER_ARM_ROUNDS:
                break
            self.meta = replace(self.meta, lever_arm_m=self.meta.lever_arm_m + dl)
            self._static_cache = {}
            est, _, _, _, _, lin, c_lin = solved
            solved = self._relinearize(est, lin, c_lin, sigma, history, rnd)
            m = solved[4]
        self.lever_arm = {"estimated": cov is not None,
                          "declared_m": declared.tolist(),
                          "lever_arm_m": np.asarray(self.meta.lever_arm_m, float).tolist(),
                          "sigma_m": None if cov is None else np.sqrt(np.diag(cov)).tolist(),
                          "rounds": rounds,
                          "note": "reference body axes, MEMS sensor relative to the reference "
                                  "point; sigma from the last fit (conditional on the "
                                  "calibration)" if cov is not None else
                                  "the drive does not turn enough for a fit: the declared arm"
                                  if self.cfg.use_velocity else "no reference velocities to "
                                  "fit it to: the declared arm"}
        return solved

    def _relinearize(self, est, lin: _Lin, c_lin: np.ndarray, sigma: np.ndarray,
                     history: list[dict], rnd: int):
        """Full relinearization passes of the whole log under the current configuration
        until a pass moves no calibration variable by convergence_sigma. ``est`` becomes
        the first pass's start (its biases set to zero): every caller passes an estimate
        it is done with (a copy of the whole log's values is ~0.45 kB per keyframe)."""
        for _ in range(max(1, self.cfg.outer_iterations)):
            # start from the previous poses, velocities and calibration
            graph, values, kinds, m = self._full_graph(lin, init=est, consume=True)
            est, cov_of = self._solve(graph, values)
            trim_heap()          # the solve's per-chunk linearizations are freed
            c = est.atVector(fx.C_KEY)
            moved = float(np.max(np.abs(c - c_lin) / np.maximum(sigma, 1e-300)))
            history.append({"iteration": len(history) + 1, "reference_round": rnd,
                            "max_move_sigma": moved, "error": graph.error(est),
                            "gauss_newton_steps_sigma": (list(self.gauss_newton) if
                                                         self.cfg.final_solver != "lm"
                                                         else None)})
            self.progress("relinearizing",
                          min(0.99, 0.8 + 0.2 * len(history) /
                              (self.cfg.outer_iterations * (1 + self.cfg.adapt_rounds))),
                          PartialEstimate(float(self.kf.time_s[-1]), self.kf.size, c, sigma))
            n_int = self.kf.size - 1
            lin = _Lin.from_c(c, self._drift_series(est, [(0, n_int, lin)], m),
                              self._attitude_errors(est, m["ref"]))
            c_lin = c
            if moved < self.cfg.convergence_sigma:
                break
        return est, cov_of, graph, kinds, m, lin, c_lin

    def _adapt_models(self, state: tuple, adapt: bool, adapt_noise: bool, rounds: int,
                      sigma: np.ndarray, history: list[dict], rng, first_round: int = 0
                      ) -> tuple[tuple, bool]:
        """Up to ``rounds`` rounds of fitting the reference error model (``adapt``) and the
        MEMS white noise (``adapt_noise``) to the posterior of ``state`` (a solve under the
        current models), each followed by a re-solve, until the models or the result they
        give settle; returns (state, whether they settled within the rounds). Rounds are
        numbered from ``first_round`` + 1 in the history."""
        if not (adapt or adapt_noise):
            return state, True
        before = None
        for rnd in range(rounds + 1):
            est, cov_of, graph, kinds, m, lin, c_lin = state
            after = (c_lin[:fx.CAL_DIM], np.sqrt(np.diag(cov_of(fx.C_KEY)))[:fx.CAL_DIM])
            if before is not None:
                shift, change = _result_change(before, after)
                if self.reference_rounds:
                    self.reference_rounds[-1].update(result_shift_sigma=shift,
                                                     result_sigma_change=change)
                if shift < SETTLED_SHIFT_SIGMA and change < SETTLED_SIGMA_CHANGE:
                    break    # the model still moves, but no longer what it determines
            if rnd == rounds:
                return state, rounds == 0          # rounds used up, the model still moving
            before = after
            draws, how = reference_fit.draw_posterior(graph, est, cov_of, rng,
                                                        self.cfg.chunk_keyframes)
            moved = 0.0
            if adapt:
                used = {"att": self.cfg.attitude_used("rimu_w" in m),
                        "pos": self.cfg.use_position, "vel": self.cfg.use_velocity}
                fits = reference_fit.fit_all(est, m, used, self.cfg, draws)
                new_cfg = reference_fit.to_config(self.cfg, fits)
                moved = reference_fit.changed(reference_fit.model_of(self.cfg),
                                              reference_fit.model_of(new_cfg))
                self.reference_rounds.append({"round": len(self.reference_rounds) + 1,
                                              "fits": reference_fit.describe(fits),
                                              "model_change": moved, "moments_from": how})
                self.cfg = new_cfg
            if adapt_noise:
                moved = max(moved, self._adapt_noise(graph, est, kinds, m, draws,
                                                     first_round + rnd, how))
            if moved < reference_fit.ADAPT_TOLERANCE:
                break
            state = self._relinearize(est, lin, c_lin, sigma, history, first_round + rnd + 1)
        return state, True

    def finish(self):
        """Process the rest of the data, then relinearize fully; returns CalibrationResult."""
        from memscal.graph.result import CalibrationResult

        self._flush_clocks()
        self.step(final=True)
        if self.elim is None or self.kf is None:
            raise MemscalError("not enough overlapping MEMS and reference data to calibrate")
        t0 = time.perf_counter()
        est = self.theta.retract(self.elim.solve(release=True))
        drift = self._drift_series(est, self._chunk_lins,
                                   _interval_of_row(np.concatenate(self._u_chunks)))
        self._u_chunks = []
        history = []
        sigma = np.sqrt(np.diag(self.elim.covariance(fx.C_KEY)))
        c_lin = est.atVector(fx.C_KEY)
        # the streaming solver is no longer needed: free it before the whole graph is built
        self.elim = self.theta = None
        trim_heap()
        lin = _Lin.from_c(c_lin, drift, self._attitude_errors(est))
        assumed = reference_fit.model_of(self.cfg)
        self.reference_rounds: list[dict] = []
        adapt = bool(self._gauss_markov_reference() and self.cfg.adapt_reference_errors)
        # the drift model is fitted too where the prior's came from the defaults
        adapt_drift = bool(self.cfg.adapt_drift and any(self.prior.gm_from_defaults))
        adapt_noise = bool(self.cfg.adapt_noise and any(self.prior.noise_from_defaults))
        self.noise_rounds: list[dict] = []
        noise_assumed = {"gyro_rad_sqrt_s": self.prior.gyro_noise,
                         "accel_m_s_sqrt_s": self.prior.accel_noise}
        rng = np.random.default_rng(20261217)    # posterior draws: the same log, the same fit
        rounds = max(0, self.cfg.adapt_rounds)
        drift_assumed = self._drift_model()
        self.lever_arm = None
        state = self._relinearize(est, lin, c_lin, sigma, history, 0)
        # the geometry first (a wrong arm looks like outliers and a wrong error model), then
        # the outliers, then the error model
        if "lever-arm" in (self.cfg.estimate_groups or ()):
            state = self._estimate_lever_arm(state, sigma, history, 0)
        state = self._reject_outliers(state, sigma, history)
        if self.cfg.vehicle is not None:
            state = self._tune_vehicle(state, sigma, history)
        auto = self.cfg.adapt_reference_errors == "auto"
        why = self._contradicted(state[2], state[0], state[3]) if adapt else None
        if adapt and auto and why is None:
            adapt = False
        state, converged = self._adapt_models(state, adapt, adapt_noise, rounds, sigma,
                                              history, rng)
        self.drift_search: list[dict] = []
        if adapt_drift and self._fit_drift(state[0], state[5]):
            after_fit = history[-1]["reference_round"] + 1
            state = self._relinearize(state[0], state[5], state[6], sigma, history, after_fit)
            # the drift now explains part of what the reference error model did: where
            # that contradicts the model, it is fitted too ("auto")
            if not adapt and auto and self._gauss_markov_reference():
                why = self._contradicted(state[2], state[0], state[3])
                if why is not None:
                    adapt = True
                    state, converged = self._adapt_models(state, True, False, rounds, sigma,
                                                          history, rng, after_fit)
        est, cov_of, graph, kinds, m, lin, c_lin = state
        self.auto_held: list[dict] = []
        self.sigma_before_holding = None
        if self.cfg.auto_hold:
            full = cov_of(fx.C_KEY)[:fx.CAL_DIM, :fx.CAL_DIM]
            pairs = groups.correlated_pairs(full)
            for idx in sorted({p["matrix_index"] for p in pairs}):
                self.prior.hold(idx)
            if pairs:
                self.auto_held = pairs
                self.sigma_before_holding = np.sqrt(np.diag(full))
                est, cov_of, graph, kinds, m, lin, c_lin = self._relinearize(
                    est, lin, c_lin, sigma, history, history[-1]["reference_round"] + 1)
        self.noise_model_fit = {"adapted": adapt_noise, "assumed": noise_assumed,
                                "used": {"gyro_rad_sqrt_s": self.prior.gyro_noise,
                                         "accel_m_s_sqrt_s": self.prior.accel_noise},
                                "rounds": self.noise_rounds}
        self.drift_model = {"adapted": any(x["used"] for x in self.drift_search),
                            "assumed": drift_assumed, "used": self._drift_model(),
                            "search": self.drift_search}
        self.reference_model = {"assumed": assumed,
                                "used": reference_fit.model_of(self.cfg),
                                "adapted": adapt, "why": why,
                                "converged": converged or not adapt,
                                "rounds": self.reference_rounds}
        cov = cov_of(fx.C_KEY)
        rb_cov = cov_of(fx.RB_KEY) if est.exists(fx.RB_KEY) else None
        self.timings["final"] = time.perf_counter() - t0
        trim_heap()
        return CalibrationResult.build(self, est, cov, graph, kinds, m, lin, history, rb_cov)


#: Gauss-Newton steps of a final solve at most, and the step of the calibration (in its
#: sigmas) below which it has converged: the next step is of the order of its square.
GAUSS_NEWTON_STEPS = 4
GAUSS_NEWTON_SIGMA = 0.1

#: Re-solves with a wider NHC sigma at most, and the vehicle factors' chi2/dim above which
#: their sigma is widened (memscal.quality's warn limit).
VEHICLE_TUNING_ROUNDS = 3
VEHICLE_RETUNE_CHI2_PER_DIM = 1.5

#: An adaptation round whose re-solve moves no calibration estimate by more than this many
#: sigmas, and no sigma by more than this fraction, ends the adaptation: a weakly determined
#: part of the model (a slow correlation time) may still move, but the result no longer does.
SETTLED_SHIFT_SIGMA = 0.1
SETTLED_SIGMA_CHANGE = 0.05


def _last_of_each_kind(values: gtsam.Values) -> list[int]:
    """The variable of the latest keyframe of each kind (X, V, B, S, EA, ...): those whose
    marginals a solve keeps (the posterior draws' scale, reference_fit.posterior_samples)."""
    last: dict[int, int] = {}
    for key in values.keys():
        kind = kind_of(key)
        if key > last.get(kind, -1):
            last[kind] = key
    return list(last.values())


def _result_change(before: tuple[np.ndarray, np.ndarray],
                   after: tuple[np.ndarray, np.ndarray]) -> tuple[float, float]:
    """Between two rounds' (estimate, sigma) of the calibration: the largest shift of an
    estimate in its sigmas and the largest relative change of a sigma."""
    (c0, s0), (c1, s1) = before, after
    return (float(np.max(np.abs(c1 - c0) / np.maximum(s1, 1e-300))),
            float(np.max(np.abs(s1 / np.maximum(s0, 1e-300) - 1.0))))


def solve_batch_lm(log: CalibrationLog, config: SmootherConfig | None = None,
                   factory: CoefficientSet | None = None):
    """Levenberg-Marquardt on the first linearization of the same graph that the streaming
    streaming pass builds (no re-preintegration). Returns (C estimate, C covariance)."""
    cfg = config or SmootherConfig()
    cal = Smoother(log.metadata, cfg, factory)
    cal.add(log.mems, log.reference, log.reference_imu if cfg.use_increments else None)
    cal._flush_clocks()
    cal.kf = cal._keyframes(final=True)
    graph, values, _, _ = cal._full_graph(cal.lin)
    saved = cfg.final_solver
    cfg.final_solver = "lm"
    try:
        est, cov_of = cal._solve(graph, values)
    finally:
        cfg.final_solver = saved
    return est.atVector(fx.C_KEY), cov_of(fx.C_KEY)
