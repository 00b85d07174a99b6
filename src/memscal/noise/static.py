"""Static IMU data for the noise analysis: the stationary part of a drive log's MEMS channel
(docs/log-format.md) or the longest static segment of a bench session (docs/bench.md).

The Allan deviation needs one uniformly sampled record of a unit at rest. The record is
checked: no gaps (a step longer than 1.5 nominal periods), and no motion (1-s means of the
angular rate off their median by more than ``MOTION_RATE_RAD_S``, or of the specific force by
more than ``MOTION_ACCEL_M_S2``); both are errors that name the file, channel and time.

Static spans of a drive log are found from the MEMS data itself (``static_spans``): runs of
1-s blocks whose mean rate and specific force stay within those limits of the run's mean and
whose scatter stays below VIBRATION_FACTOR times the quietest blocks' (a rolling car
vibrates), and, where the log has a reference, below REST_SPEED_M_S; a guard block is left
off each end. The reference alone (its speed) reacts late: a car accelerating at 1 m/s^2
reaches 0.3 m/s after 0.3 s, and its pitch changes before that.

Public names: StaticRecord, load_static_record, static_spans, MOTION_RATE_RAD_S,
MOTION_ACCEL_M_S2, VIBRATION_FACTOR, REST_SPEED_M_S, MIN_STATIC_S.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from memscal.errors import LogFormatError, MemscalError

#: 1-s mean rate off the record's median by more than this is motion, rad/s (0.3 deg/s).
MOTION_RATE_RAD_S = 5e-3
#: 1-s mean specific force off the record's median by more than this is motion, m/s^2.
MOTION_ACCEL_M_S2 = 0.05


#: A 1-s block whose scatter exceeds this many times the quietest blocks' is vibrating.
VIBRATION_FACTOR = 3.0
#: Horizontal reference speed below which the car can be at rest, m/s.
REST_SPEED_M_S = 0.05
#: Shortest static span ``static_spans`` reports, s.
MIN_STATIC_S = 30.0


def static_spans(time_s: np.ndarray, dtheta: np.ndarray, dvel: np.ndarray, dt_s: float,
                 ref_time_s: np.ndarray | None = None, ref_speed_m_s: np.ndarray | None = None,
                 min_length_s: float = MIN_STATIC_S) -> list[tuple[float, float]]:
    """(start_s, end_s) of the spans where the unit is at rest by its own increments (and
    the reference's speed, where given), longest first."""
    w = max(round(1.0 / dt_s), 1)
    nb = time_s.size // w
    if nb < 3:
        return []
    sl = slice(0, nb * w)
    dur = w * dt_s
    rate = dtheta[sl].reshape(nb, w, 3)
    force = dvel[sl].reshape(nb, w, 3)
    r_mean, f_mean = rate.sum(axis=1) / dur, force.sum(axis=1) / dur
    # scatter of the samples within each block (white noise, vibration)
    scatter = np.linalg.norm(rate.std(axis=1), axis=1) / np.sqrt(dt_s)
    quiet = np.percentile(scatter, 10.0)
    calm = scatter <= VIBRATION_FACTOR * max(quiet, 1e-12)
    t_end = time_s[w - 1::w][:nb]
    if ref_time_s is not None and ref_speed_m_s is not None and ref_time_s.size > 1:
        fast = ref_speed_m_s >= REST_SPEED_M_S
        # a block is moving by the reference if any of its reference samples is fast
        cum = np.concatenate([[0], np.cumsum(fast)])
        a = np.searchsorted(ref_time_s, t_end - dur, side="left")
        b = np.searchsorted(ref_time_s, t_end, side="right")
        calm &= cum[b] - cum[a] == 0
    spans, start = [], None
    acc_r = acc_f = None
    n = 0
    for k in range(nb + 1):
        ok = k < nb and calm[k]
        if ok and start is not None:
            mr, mf = acc_r / n, acc_f / n
            ok = (np.linalg.norm(r_mean[k] - mr) <= MOTION_RATE_RAD_S
                  and np.linalg.norm(f_mean[k] - mf) <= MOTION_ACCEL_M_S2)
        if ok and start is not None:
            acc_r, acc_f, n = acc_r + r_mean[k], acc_f + f_mean[k], n + 1
            continue
        if start is not None and n >= 3:
            # leave a guard block off each end (motion starts within a block)
            a, b = start + 1, start + n - 2
            if (b - a + 1) * dur >= min_length_s:
                spans.append((float(t_end[a] - dur), float(t_end[b])))
        start = None
        if k < nb and calm[k]:
            start, acc_r, acc_f, n = k, r_mean[k].copy(), f_mean[k].copy(), 1
    return sorted(spans, key=lambda s: s[0] - s[1])


@dataclass
class StaticRecord:
    """Increments of a unit at rest, sensor axes (FRD).

    dtheta_rad, dvel_m_s: (N, 3) angle (rad) and velocity (m/s) increments; dt_s: sample
    period, s; start_s, end_s: the span on the source's time base, s; origin: file and
    channel (or segment) it came from; unit_serial, imu_model: the unit.
    """

    dtheta_rad: np.ndarray
    dvel_m_s: np.ndarray
    dt_s: float
    start_s: float
    end_s: float
    origin: str
    unit_serial: str = ""
    imu_model: str = ""

    @property
    def duration_s(self) -> float:
        return self.dtheta_rad.shape[0] * self.dt_s


def _check(time_s: np.ndarray, dtheta: np.ndarray, dvel: np.ndarray, dt_s: float,
           where: str) -> None:
    steps = np.diff(time_s)
    bad = np.flatnonzero(steps > 1.5 * dt_s)
    if bad.size:
        k = int(bad[0])
        raise MemscalError(f"{where}: gap of {steps[k]:.4f} s after t = {time_s[k]:.3f} s "
                           f"({bad.size} gaps); the Allan deviation needs one gap-free "
                           "record: choose a part with --start/--end")
    w = max(round(1.0 / dt_s), 1)
    nw = dtheta.shape[0] // w
    if nw < 2:
        return
    rate = dtheta[:nw * w].reshape(nw, w, 3).sum(axis=1) / (w * dt_s)
    force = dvel[:nw * w].reshape(nw, w, 3).sum(axis=1) / (w * dt_s)
    for name, x, lim, unit in (("angular rate", rate, MOTION_RATE_RAD_S, "rad/s"),
                               ("specific force", force, MOTION_ACCEL_M_S2, "m/s^2")):
        off = np.linalg.norm(x - np.median(x, axis=0), axis=1)
        moving = np.flatnonzero(off > lim)
        if moving.size:
            k = int(moving[0]) * w
            raise MemscalError(
                f"{where}: the unit moves at t = {time_s[k]:.1f} s ({name} off its median by "
                f"{off[moving[0]]:.3g} {unit} > {lim:g}); the noise analysis needs static "
                "data: choose a static part with --start/--end")


def _from_drive_log(path: Path, start_s: float | None, end_s: float | None) -> StaticRecord:
    from memscal.io import schemas as S
    from memscal.io.reader import read_log

    log = read_log(path)
    mems, meta = log.mems, log.metadata
    dt = 1.0 / meta.mems_rate_hz
    if start_s is None or end_s is None:
        # the static span by the data themselves (and the reference's speed)
        ref = log.reference
        speed = np.hypot(ref.vel_ned_m_s[:, 0], ref.vel_ned_m_s[:, 1]) if len(ref) else None
        spans = static_spans(mems.time_s, mems.dtheta_rad, mems.dvel_m_s, dt,
                             ref.time_s if len(ref) else None, speed)
        if start_s is not None or end_s is not None:
            at = float(start_s if start_s is not None else end_s)
            spans = [s for s in spans if s[0] <= at <= s[1]]
        if not spans:
            where = ("" if start_s is None and end_s is None
                     else f" containing t = {at:.1f} s")
            raise MemscalError(f"{path}: channel {S.TOPIC_MEMS}: no static span of at least "
                               f"{MIN_STATIC_S:g} s{where} (rate within "
                               f"{MOTION_RATE_RAD_S:g} rad/s, specific force within "
                               f"{MOTION_ACCEL_M_S2:g} m/s^2, no vibration); give "
                               "--start/--end")
        span = spans[0]
        lo = span[0] if start_s is None else max(float(start_s), span[0])
        hi = span[1] if end_s is None else min(float(end_s), span[1])
    else:
        lo, hi = float(start_s), float(end_s)
    k0, k1 = np.searchsorted(mems.time_s, [lo, hi], side="left")
    where = f"{path}: channel {S.TOPIC_MEMS} ({lo:.1f} .. {hi:.1f} s)"
    if k1 - k0 < 20:
        raise MemscalError(f"{where}: {k1 - k0} samples; the noise analysis needs a static "
                           "record of many samples")
    sel = mems.slice(int(k0), int(k1))
    _check(sel.time_s, sel.dtheta_rad, sel.dvel_m_s, dt, where)
    return StaticRecord(sel.dtheta_rad, sel.dvel_m_s, dt, float(sel.time_s[0]),
                        float(sel.time_s[-1]), f"{path} channel {S.TOPIC_MEMS}",
                        meta.unit_serial, meta.imu_model)


def _from_bench_log(path: Path, segment: str | None) -> StaticRecord:
    from memscal.bench.log import read_bench_log
    from memscal.bench.segments import detect_segments

    session, segments = read_bench_log(path)
    segments = segments if segments is not None else detect_segments(session)
    statics = [s for s in segments if s.kind == "static"]
    if segment is not None:
        statics = [s for s in statics if s.name == segment]
        if not statics:
            names = ", ".join(s.name for s in segments if s.kind == "static") or "none"
            raise MemscalError(f"{path}: no static segment named {segment!r} (static "
                               f"segments: {names})")
    if not statics:
        raise MemscalError(f"{path}: the bench session has no static segment")
    seg = max(statics, key=lambda s: s.stop - s.start)
    t = session.time_s[seg.start:seg.stop]
    where = f"{path}: static segment {seg.name!r} ({t[0]:.1f} .. {t[-1]:.1f} s)"
    dth, dv = session.dtheta_rad[seg.start:seg.stop], session.dvel_m_s[seg.start:seg.stop]
    _check(t, dth, dv, session.dt_s, where)
    return StaticRecord(dth, dv, session.dt_s, float(t[0]), float(t[-1]),
                        f"{path} segment {seg.name}", session.unit_serial, session.imu_model)


def load_static_record(path: str | os.PathLike, start_s: float | None = None,
                       end_s: float | None = None, segment: str | None = None
                       ) -> StaticRecord:
    """Static data from a drive log (the span ``start_s``..``end_s``; a bound not given
    comes from the static span found in the data, ``static_spans``: the longest, or the one
    holding the bound that is given) or a bench log (segment ``segment``, default: the
    longest static one)."""
    path = Path(path)
    try:
        record = _from_drive_log(path, start_s, end_s)
        if segment is not None:
            raise MemscalError(f"{path}: --segment applies to bench logs; this is a drive log")
        return record
    except LogFormatError as drive_error:
        if "not a memscal calibration log" not in str(drive_error):
            raise
    if start_s is not None or end_s is not None:
        raise MemscalError(f"{path}: --start/--end apply to drive logs; for a bench log "
                           "choose a static segment with --segment")
    return _from_bench_log(path, segment)
