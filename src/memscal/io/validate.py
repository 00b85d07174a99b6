"""Check a calibration log for the defects that spoil a calibration, before running one.

Each defect is a Finding with a severity: ``fatal`` (the log cannot be used: a required
channel is missing, MEMS and reference times do not overlap, the file is unreadable),
``error`` (the data are wrong: time going backwards or repeated, NaN/inf, a rate that is not
the declared one, units that look like deg/s or g, a non-unit quaternion, latitude/longitude
out of range), ``warning`` (usable with care: gaps, partial overlap, counter jumps, a file
that was not closed) or ``info``. Every message names the channel, the field and the time.

Checks and thresholds:
    gaps             time step > 2.5 nominal periods (declared rate, else the measured one);
                     for the reference these are outages, which no estimator bridges
    stamps           IMU stamps scattering about the sample clock by > 1 us: info where the
                     estimators regularize them (sample counter, or unambiguous periods),
                     warning where they cannot (memscal.io.timing)
    rate             measured median rate more than 2 % from the metadata rate
    deg/s for rad/s  while turning (reference attitude rotates > 0.05 rad in a second), the
                     IMU's rotation over each second divided by the reference's: median 20..150
                     means deg/s (57.3), outside 0.5..2 another scale error. Without reference
                     turns: |dtheta|/dt median or 99th percentile > 10 rad/s (a car never turns
                     that fast for long). Single samples > 30 rad/s are a warning.
    g for m/s^2      median |dvel|/dt (about g = 9.8 m/s^2 for a car) between 0.5 and 2
    quaternion       | |q| - 1 | > 1e-5;  latitude |lat| > pi/2, longitude |lon| > pi rad

Public names:
    Finding, Gap, ChannelReport, LogReport, SEVERITIES
    analyze_file(path) -> LogReport        one streaming pass (a 1-hour log in about 1 s)
    analyze_log(CalibrationLog) -> LogReport
    validate_file(path) -> list[Finding];  validate_log(log) -> list[Finding]
    validate(path or CalibrationLog) -> list[Finding]
    reader_findings(LogReader) -> list[Finding];  raise_if_fatal(findings, source)
    read_validated(path) -> CalibrationLog  read and check: fatal findings raise
                                            LogFormatError, errors and warnings are logged
"""

from __future__ import annotations

import logging
import math
import os
from dataclasses import asdict, dataclass, field

import numpy as np

from memscal.errors import LogFormatError
from memscal.io import schemas as S
from memscal.io.reader import ChannelInfo, LogReader
from memscal.io.records import (
    BODY_FRAME,
    NAV_FRAME,
    CalibrationLog,
    GnssFixes,
    ImuSamples,
    LogMetadata,
    ReferenceNav,
)

SEVERITIES = ("fatal", "error", "warning", "info")
GAP_PERIODS = 2.5          # a gap is a time step longer than this many nominal periods
RATE_TOLERANCE = 0.02      # relative difference of measured and declared rate
MAX_SUSTAINED_RATE = 10.0  # rad/s, median or 99th percentile of |omega|
MAX_PEAK_RATE = 30.0       # rad/s, any sample
TURNING_RAD = 0.05         # reference rotation in a 1-s bin that counts as turning, rad
QUAT_TOLERANCE = 1e-5
TIME_BASES = ("gps", "host_monotonic", "unix", "sim")
_SHOW = 5                  # examples listed per finding

_log = logging.getLogger("memscal.io")


@dataclass
class Finding:
    """One defect. ``channel`` is the topic ("" for the file or metadata), ``field`` the
    record field or metadata key ("" if none), ``time_s`` the first time it occurs."""

    severity: str
    channel: str
    field: str
    time_s: float | None
    message: str

    def __str__(self) -> str:
        return f"{self.severity}: {self.message}"


@dataclass
class Gap:
    start_s: float    # time of the last sample before the gap, s
    length_s: float   # time step across the gap, s


@dataclass
class ChannelReport:
    """A channel as seen by the checks (rates in Hz, times in s)."""

    topic: str
    schema: str
    messages: int
    samples: int | None
    first_time_s: float | None
    last_time_s: float | None
    declared_rate_hz: float | None = None
    measured_rate_hz: float | None = None
    gap_count: int = 0
    gaps: list[Gap] = field(default_factory=list)
    known: bool = True

    @property
    def duration_s(self) -> float | None:
        if self.first_time_s is None or self.last_time_s is None:
            return None
        return self.last_time_s - self.first_time_s


@dataclass
class LogReport:
    """Everything ``memscal inspect`` shows about a log."""

    path: str | None
    metadata: LogMetadata | None
    channels: list[ChannelReport]
    findings: list[Finding]
    format: str | None = None
    complete: bool | None = None
    file_size: int | None = None

    def count(self, severity: str) -> int:
        return sum(f.severity == severity for f in self.findings)

    @property
    def exit_code(self) -> int:
        """2 with a fatal finding, 1 with an error, else 0."""
        return 2 if self.count("fatal") else 1 if self.count("error") else 0

    @property
    def reference_kind(self) -> str:
        """What the log is calibrated against: "ins" (a reference navigation solution),
        "gnss" (GNSS fixes alone, memscal.gnss_reference) or "none"."""
        have = {c.topic for c in self.channels if c.samples}
        return ("ins" if S.TOPIC_REFERENCE in have else
                "gnss" if S.TOPIC_GNSS in have else "none")

    def to_dict(self) -> dict:
        """A JSON-able document (NaN and inf become None)."""
        doc = {"path": self.path, "file_size_bytes": self.file_size, "format": self.format,
               "complete": self.complete,
               "metadata": None if self.metadata is None else S.metadata_to_dict(self.metadata),
               "channels": [dict(asdict(c), duration_s=c.duration_s) for c in self.channels],
               "findings": [asdict(f) for f in self.findings],
               "reference_kind": self.reference_kind,
               "counts": {s: self.count(s) for s in SEVERITIES}, "exit_code": self.exit_code}
        return _clean(doc)


def _clean(x):
    if isinstance(x, float | np.floating):
        return float(x) if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_clean(v) for v in x]
    if isinstance(x, np.integer):
        return int(x)
    return x


def _t(t: float | None) -> str:
    return "" if t is None or not math.isfinite(t) else f" t={t:.3f} s"


class _TopicCheck:
    """Streaming checks of one data topic: feed record batches, then finish()."""

    def __init__(self, topic: str, meta: LogMetadata) -> None:
        self.topic = topic
        self.declared = getattr(meta, S.RATE_FIELDS[topic])
        self.n = 0
        self.times: list[np.ndarray] = []
        self.dtheta: list[np.ndarray] = []    # IMU angle increments, (n, 3) per batch
        self.acc: list[np.ndarray] = []       # IMU |dvel| per sample
        self.quats: list[np.ndarray] = []     # reference attitude
        self.rate_scale: float | None = None  # IMU / reference rotation, set before finish()
        self.counters: list[np.ndarray] = []
        self.bad: dict[tuple[str, str], list] = {}  # (kind, field) -> [count, t, detail]
        self.findings: list[Finding] = []

    def _note(self, kind: str, name: str, mask: np.ndarray, t: np.ndarray, detail=None):
        if not mask.any():
            return
        k = int(np.argmax(mask))
        entry = self.bad.setdefault((kind, name), [0, float(t[k]), self.n + k,
                                                   None if detail is None else detail[k]])
        entry[0] += int(mask.sum())

    def feed(self, rec) -> None:
        t = rec.time_s
        self.times.append(t)
        for name, arr in vars(rec).items():
            if isinstance(arr, np.ndarray) and arr.dtype.kind == "f":
                bad = ~np.isfinite(arr)
                self._note("nonfinite", name, bad if bad.ndim == 1 else bad.any(axis=1), t)
        if isinstance(rec, ImuSamples):
            self.dtheta.append(rec.dtheta_rad)
            self.acc.append(np.linalg.norm(rec.dvel_m_s, axis=1))
            if rec.counter is not None:
                self.counters.append(rec.counter)
        if isinstance(rec, ReferenceNav):
            self.quats.append(rec.quat_bn)
            dev = np.abs(np.linalg.norm(rec.quat_bn, axis=1) - 1.0)
            self._note("quat", "quat_bn", dev > QUAT_TOLERANCE, t, dev)
        if isinstance(rec, ReferenceNav | GnssFixes):
            self._note("range", "lat_rad", np.abs(rec.lat_rad) > math.pi / 2, t, rec.lat_rad)
            self._note("range", "lon_rad", np.abs(rec.lon_rad) > math.pi, t, rec.lon_rad)
            for name in ("pos_sigma_m", "vel_sigma_m_s", "att_sigma_rad"):
                arr = getattr(rec, name, None)
                if arr is not None:
                    self._note("negative", name, (arr < 0).any(axis=1), t)
        self.n += t.size

    def _add(self, severity: str, name: str, t: float | None, text: str) -> None:
        self.findings.append(Finding(severity, self.topic, name, t,
                                     f"{self.topic} {name}{_t(t)}: {text}"))

    def finish(self, report: ChannelReport) -> None:
        t = np.concatenate(self.times) if self.times else np.empty(0)
        report.declared_rate_hz = self.declared
        for (kind, name), (count, t0, k, detail) in self.bad.items():
            where = f"first at sample {k}" + ("" if math.isfinite(t0) else " (time unknown)")
            t0 = t0 if math.isfinite(t0) else None
            if kind == "nonfinite":
                self._add("error", name, t0, f"{count} samples with NaN or inf, {where}")
            elif kind == "quat":
                self._add("error", name, t0, f"{count} quaternions are not unit norm "
                          f"(| |q| - 1 | = {detail:.2e} > {QUAT_TOLERANCE:g}), {where}")
            elif kind == "range":
                limit = "pi/2" if name == "lat_rad" else "pi"
                self._add("error", name, t0, f"{count} values outside +-{limit} rad (first "
                          f"{detail:.6g}), {where}: degrees given as radians?")
            else:
                self._add("error", name, t0, f"{count} negative 1-sigma values, {where}")
        if t.size < 2:
            return
        d = np.diff(t)
        self._time_order(t, d)
        period = self._rate(report, d)
        if period is not None:
            self._gaps(report, t, d, period)
            if self.dtheta:
                self._units(t, d, period)
        if self.counters:
            self._counter(t, np.concatenate(self.counters))
        if self.dtheta and np.all(d > 0):
            self._stamps(t, period)

    def _stamps(self, t: np.ndarray, period: float | None) -> None:
        """How the stamps scatter about the sample clock, and what the estimators do about
        it (memscal.io.timing)."""
        from memscal.io import timing

        k = int(np.searchsorted(t, t[0] + timing.DECIDE_S))
        if self.counters:
            c = np.concatenate(self.counters)
            a = timing.assess_stamps(t[:k], timing.unwrap_counter(c[:k]), "counter")
        elif period:
            a = timing.assess_stamps(t[:k], timing.number_by_stamps(t[:k], period), "stamps")
        else:
            return
        if a.jitter_rms_s is None or a.jitter_rms_s < timing.REGULAR_JITTER_S:
            return
        severity = "info" if a.mode == "fit" else "warning"
        self._add(severity, "time_s", float(t[0]),
                  f"{a.note} (calibrate, ekf, compare and navigate)")

    def _time_order(self, t: np.ndarray, d: np.ndarray) -> None:
        for mask, what in ((d < 0, "goes backwards"), (d == 0, "repeats (duplicated time)")):
            if mask.any():
                k = int(np.argmax(mask))
                self._add("error", "time_s", float(t[k + 1]),
                          f"time {what} {int(mask.sum())} times; first at sample {k + 1}: "
                          f"{t[k + 1]:.6f} s after {t[k]:.6f} s")

    def _rate(self, report: ChannelReport, d: np.ndarray) -> float | None:
        steps = d[np.isfinite(d) & (d > 0)]
        if steps.size == 0:
            return None
        measured = 1.0 / float(np.median(steps))
        report.measured_rate_hz = measured
        declared = self.declared
        key = S.RATE_FIELDS[self.topic]
        if declared is None or not declared > 0:
            self.findings.append(Finding("info", self.topic, key, None,
                                         f"{self.topic}: metadata {key} is not declared; "
                                         f"measured {measured:.4g} Hz is used"))
            return 1.0 / measured
        if abs(measured / declared - 1.0) > RATE_TOLERANCE:
            self._add("error", "time_s", None,
                      f"measured median rate {measured:.4g} Hz differs from metadata {key} = "
                      f"{declared:.4g} Hz by {100 * abs(measured / declared - 1):.1f} % "
                      f"(> {100 * RATE_TOLERANCE:.0f} %)")
        return 1.0 / declared

    def _gaps(self, report: ChannelReport, t: np.ndarray, d: np.ndarray, period: float):
        idx = np.flatnonzero(d > GAP_PERIODS * period)
        report.gap_count = int(idx.size)
        report.gaps = [Gap(float(t[k]), float(d[k])) for k in idx[:_SHOW]]
        if idx.size:
            shown = ", ".join(f"{g.length_s:.3f} s at {g.start_s:.3f} s" for g in report.gaps)
            what = ("outages (no estimator uses reference data across them)"
                    if self.topic == S.TOPIC_REFERENCE else "gaps")
            self._add("warning", "time_s", float(t[idx[0]]),
                      f"{idx.size} {what} longer than {GAP_PERIODS} nominal periods "
                      f"({GAP_PERIODS * period * 1e3:.1f} ms), {float(d[idx].sum()):.3f} s in "
                      f"total; first: {shown}")

    def _units(self, t: np.ndarray, d: np.ndarray, period: float) -> None:
        dt = np.concatenate(([period], d))
        ok = np.isfinite(dt) & (dt > 0)
        rate = np.linalg.norm(np.concatenate(self.dtheta)[ok], axis=1) / dt[ok]
        force = np.concatenate(self.acc)[ok] / dt[ok]
        tt = t[ok]
        rate, force = rate[np.isfinite(rate)], force[np.isfinite(force)]
        scale = self.rate_scale
        if scale is not None and 20.0 < scale < 150.0:
            self._add("error", "dtheta_rad", None,
                      f"while turning, the angular increments add up to {scale:.2f} times the "
                      "rotation of the reference attitude: deg/s stored as rad/s (180/pi = 57.3)?")
        elif scale is not None and not 0.5 <= scale <= 2.0:
            self._add("error", "dtheta_rad", None,
                      f"while turning, the angular increments add up to {scale:.2f} times the "
                      "rotation of the reference attitude (expected 1): wrong units or scale?")
        if rate.size:
            med, p99 = float(np.median(rate)), float(np.percentile(rate, 99))
            if scale is None and (med > MAX_SUSTAINED_RATE or p99 > MAX_SUSTAINED_RATE):
                self._add("error", "dtheta_rad", None,
                          f"angular rate |dtheta|/dt has median {med:.3g} rad/s and 99th "
                          f"percentile {p99:.3g} rad/s (> {MAX_SUSTAINED_RATE:g} rad/s): a car "
                          "does not turn that fast for long; deg/s stored as rad/s?")
            elif rate.max() > MAX_PEAK_RATE:
                k = int(np.argmax(rate > MAX_PEAK_RATE))
                self._add("warning", "dtheta_rad", float(tt[k]),
                          f"{int((rate > MAX_PEAK_RATE).sum())} samples with angular rate "
                          f"> {MAX_PEAK_RATE:g} rad/s (max {rate.max():.3g} rad/s): spikes, "
                          "or deg/s stored as rad/s?")
        if force.size:
            med = float(np.median(force))
            if 0.5 <= med <= 2.0:
                self._add("error", "dvel_m_s", None,
                          f"median specific force |dvel|/dt is {med:.3g}, about 1: the data "
                          "look like g, not m/s^2 (a car feels about 9.8 m/s^2)")
            elif not 5.0 <= med <= 20.0:
                self._add("error", "dvel_m_s", None,
                          f"median specific force |dvel|/dt is {med:.3g} m/s^2, expected about "
                          "9.8 m/s^2 for a car: wrong units or scale?")

    def _counter(self, t: np.ndarray, c: np.ndarray) -> None:
        step = (c[1:] - c[:-1]).astype(np.uint32)  # wraps at 2^32 like the device counter
        jump = step != 1
        if jump.any():
            k = int(np.argmax(jump))
            lost = int(np.clip(step[jump].astype(np.int64) - 1, 0, 2**31).sum())
            self._add("warning", "counter", float(t[k + 1]),
                      f"sample counter does not step by 1 at {int(jump.sum())} samples "
                      f"({lost} samples missing by the counter); first at sample {k + 1}: "
                      f"{int(c[k])} -> {int(c[k + 1])}")


def _rate_scale(imu: _TopicCheck, ref: _TopicCheck) -> float | None:
    """Median over 1-s bins where the reference turns of |sum of IMU dtheta| / (rotation angle
    of the reference attitude); None without enough turning or with unordered times."""
    if not imu.dtheta or not ref.quats:
        return None
    ti, tr = np.concatenate(imu.times), np.concatenate(ref.times)
    if not (np.all(np.diff(tr) > 0) and np.all(np.isfinite(ti))):
        return None
    t0, t1 = max(ti[0], tr[0]), min(ti[-1], tr[-1])
    if not t1 - t0 >= 5.0:
        return None
    bins = int(t1 - t0)
    k = np.floor(ti - t0)
    inside = (k >= 0) & (k < bins)
    k = k[inside].astype(np.int64)
    dtheta = np.concatenate(imu.dtheta)[inside]
    net = np.sqrt(sum(np.bincount(k, weights=dtheta[:, i], minlength=bins) ** 2
                      for i in range(3)))
    q = np.concatenate(ref.quats)
    edge = np.searchsorted(tr, t0 + np.arange(bins + 1), side="left") - 1
    a, b = q[np.clip(edge[:-1], 0, None)], q[edge[1:]]
    vec = a[:, :1] * b[:, 1:] - b[:, :1] * a[:, 1:] - np.cross(a[:, 1:], b[:, 1:])
    turn = 2 * np.arcsin(np.clip(np.linalg.norm(vec, axis=1), 0.0, 1.0))
    turning = (turn > TURNING_RAD) & (edge[:-1] >= 0) & np.isfinite(net)
    if turning.sum() < 5:
        return None
    return float(np.median(net[turning] / turn[turning]))


def _range(t_parts: list[np.ndarray]) -> tuple[float, float] | None:
    t = np.concatenate(t_parts) if t_parts else np.empty(0)
    t = t[np.isfinite(t)]
    return (float(t.min()), float(t.max())) if t.size else None


def _cross_checks(meta: LogMetadata, checks: dict[str, _TopicCheck],
                  unusable: set[str]) -> list[Finding]:
    out = []
    ranges = {topic: _range(c.times) for topic, c in checks.items()}
    has_reference = {t for t in S.REFERENCE_TOPICS if ranges.get(t) is not None}
    if not has_reference and not unusable & set(S.REFERENCE_TOPICS):
        out.append(Finding("fatal", S.TOPIC_REFERENCE, "", None,
                           f"{S.TOPIC_REFERENCE}: no reference to calibrate against: "
                           f"{S.TOPIC_REFERENCE} ({S.TOPIC_TITLES[S.TOPIC_REFERENCE]}) and "
                           f"{S.TOPIC_GNSS} ({S.TOPIC_TITLES[S.TOPIC_GNSS]}) are both missing "
                           "or empty"))
    elif has_reference == {S.TOPIC_GNSS}:
        out.append(Finding("info", S.TOPIC_REFERENCE, "", None,
                           f"{S.TOPIC_REFERENCE}: absent; the log is calibrated against "
                           f"{S.TOPIC_GNSS} alone (GNSS position and velocity, no reference "
                           "attitude)"))
    for topic in S.DATA_TOPICS:
        if ranges.get(topic) is None and topic not in unusable:
            title = S.TOPIC_TITLES[topic]
            if topic in S.REFERENCE_TOPICS and not (
                    topic == S.TOPIC_GNSS and S.TOPIC_REFERENCE in has_reference):
                continue        # said above: what the log is calibrated against
            if topic in S.REQUIRED_TOPICS:
                out.append(Finding("fatal", topic, "", None, f"{topic}: required channel "
                                   f"({title}) is missing or has no samples"))
            else:
                out.append(Finding("info", topic, "", None, f"{topic}: optional channel "
                                   f"({title}) is absent"))
    mems = ranges.get(S.TOPIC_MEMS)
    for topic in (S.TOPIC_REFERENCE, S.TOPIC_REFERENCE_IMU, S.TOPIC_GNSS):
        other = ranges.get(topic)
        if mems is None or other is None:
            continue
        lo, hi = max(mems[0], other[0]), min(mems[1], other[1])
        span = f"{S.TOPIC_MEMS} {mems[0]:.3f}..{mems[1]:.3f} s, {topic} " \
               f"{other[0]:.3f}..{other[1]:.3f} s"
        if hi <= lo:
            # the reference calibrated against (GNSS where there is no reference INS)
            sev = ("fatal" if topic == S.TOPIC_REFERENCE or (
                topic == S.TOPIC_GNSS and S.TOPIC_REFERENCE not in has_reference)
                else "warning")
            out.append(Finding(sev, topic, "time_s", other[0],
                               f"{topic} time_s: no overlap with the MEMS samples ({span}); "
                               f"same time base? (metadata time_base={meta.time_base!r})"))
        elif mems[1] - mems[0] - (hi - lo) > 1.0 and topic == S.TOPIC_REFERENCE:
            pct = 100 * (hi - lo) / (mems[1] - mems[0])
            missing = []
            if lo > mems[0] + 0.5:
                missing.append(f"before t={lo:.3f} s")
            if hi < mems[1] - 0.5:
                missing.append(f"after t={hi:.3f} s")
            out.append(Finding("warning", topic, "time_s", lo if lo > mems[0] + 0.5 else hi,
                               f"{topic} time_s: covers only {pct:.1f} % of the MEMS time "
                               f"range ({span}): no reference {' and '.join(missing)}; "
                               "MEMS samples there are not used"))
    if meta.stationary_end_s is not None and mems is not None and \
            not mems[0] <= meta.stationary_end_s <= mems[1]:
        out.append(Finding("warning", "", "stationary_end_s", meta.stationary_end_s,
                           f"metadata stationary_end_s = {meta.stationary_end_s} s is outside "
                           f"the MEMS time range {mems[0]:.3f}..{mems[1]:.3f} s"))
    return out


def _metadata_checks(meta: LogMetadata) -> list[Finding]:
    out = []
    for key, want in (("body_frame", BODY_FRAME), ("nav_frame", NAV_FRAME)):
        if getattr(meta, key) != want:
            out.append(Finding("error", "", key, None, f"metadata {key} is "
                               f"{getattr(meta, key)!r}; memscal logs use {want!r}"))
    if not (isinstance(meta.mems_rate_hz, int | float) and meta.mems_rate_hz > 0):
        out.append(Finding("error", "", "mems_rate_hz", None,
                           f"metadata mems_rate_hz = {meta.mems_rate_hz!r} must be > 0"))
    if meta.time_base not in TIME_BASES:
        out.append(Finding("warning", "", "time_base", None, f"metadata time_base "
                           f"{meta.time_base!r} is not one of {', '.join(TIME_BASES)}"))
    return out


def _report(info: ChannelInfo) -> ChannelReport:
    return ChannelReport(info.topic, info.schema, info.messages, info.samples,
                         info.first_time_s, info.last_time_s, known=info.known)


def _finish(meta: LogMetadata, checks: dict[str, _TopicCheck],
            reports: dict[str, ChannelReport], unusable: set[str] = frozenset()) -> list[Finding]:
    findings = _metadata_checks(meta)
    for topic in (S.TOPIC_MEMS, S.TOPIC_REFERENCE_IMU):
        if topic in checks and S.TOPIC_REFERENCE in checks:
            checks[topic].rate_scale = _rate_scale(checks[topic], checks[S.TOPIC_REFERENCE])
    for topic, check in checks.items():
        check.finish(reports[topic])
        findings += check.findings
    return findings + _cross_checks(meta, checks, unusable)


def reader_findings(reader: LogReader) -> list[Finding]:
    """File-level findings of an opened log (not closed by its writer)."""
    if reader.complete:
        return []
    where = "" if reader.truncated_at_byte is None else \
        f"; readable up to byte {reader.truncated_at_byte} of {reader.file_size}"
    return [Finding("warning", "", "", None, f"{reader.path}: the file has no MCAP summary/"
                    f"footer (writer killed or still writing){where}: data after the last "
                    "complete chunk are lost")]


def analyze_file(path: str | os.PathLike) -> LogReport:
    """Check a log file in one streaming pass; unreadable files give a fatal finding."""
    report = LogReport(str(path), None, [], [])
    try:
        reader = LogReader(path)
    except LogFormatError as exc:
        report.findings.append(Finding("fatal", "", "", None, str(exc)))
        return report
    report.metadata, report.format = reader.metadata, reader.format
    report.complete, report.file_size = reader.complete, reader.file_size
    checks: dict[str, _TopicCheck] = {}
    reports: dict[str, ChannelReport] = {}
    findings: list[Finding] = []
    try:
        infos = reader.channels()
        usable = []
        for info in infos:
            reports[info.topic] = _report(info)
            if info.problem is not None:
                findings.append(Finding("fatal" if info.topic in S.REQUIRED_TOPICS else "error",
                                        info.topic, "", None, info.problem))
            elif not info.known:
                findings.append(Finding("info", info.topic, "", None, f"{info.topic}: channel "
                                        f"with schema {info.schema!r} is not memscal data; "
                                        "ignored"))
            elif info.topic in S.TOPIC_SCHEMAS:
                usable.append(info.topic)
                checks[info.topic] = _TopicCheck(info.topic, reader.metadata)
        for topic, rec in reader.iter_batches(usable):
            checks[topic].feed(rec)
    except LogFormatError as exc:
        findings.append(Finding("fatal", "", "", None, str(exc)))
        report.channels = list(reports.values())
        report.findings = reader_findings(reader) + findings
        return report
    unusable = {info.topic for info in infos if info.problem is not None}
    findings += _finish(reader.metadata, checks, reports, unusable)
    report.channels = list(reports.values())
    report.findings = reader_findings(reader) + findings
    return report


def analyze_log(log: CalibrationLog) -> LogReport:
    """Check an in-memory CalibrationLog (same checks as analyze_file)."""
    parts = {S.TOPIC_MEMS: (log.mems, S.IMU_INCREMENTS),
             S.TOPIC_REFERENCE: (log.reference, S.REFERENCE_NAV),
             S.TOPIC_REFERENCE_IMU: (log.reference_imu, S.IMU_INCREMENTS),
             S.TOPIC_GNSS: (log.gnss, S.GNSS_FIX)}
    checks, reports = {}, {}
    for topic, (rec, schema) in parts.items():
        if rec is None or len(rec) == 0:
            continue
        t = rec.time_s
        reports[topic] = ChannelReport(topic, schema.name, 0, len(rec), float(t[0]),
                                       float(t[-1]))
        checks[topic] = _TopicCheck(topic, log.metadata)
        checks[topic].feed(rec)
    findings = _finish(log.metadata, checks, reports)
    return LogReport(None, log.metadata, list(reports.values()), findings)


def validate_file(path: str | os.PathLike) -> list[Finding]:
    """Findings of a log file (streaming; see analyze_file)."""
    return analyze_file(path).findings


def validate_log(log: CalibrationLog) -> list[Finding]:
    """Findings of an in-memory log."""
    return analyze_log(log).findings


def validate(source: str | os.PathLike | CalibrationLog) -> list[Finding]:
    """validate_log for a CalibrationLog, validate_file for a path."""
    if isinstance(source, CalibrationLog):
        return validate_log(source)
    return validate_file(source)


def read_validated(path: str | os.PathLike) -> CalibrationLog:
    """Read a whole log and check it: fatal findings raise LogFormatError naming the file,
    errors and warnings are logged to ``memscal.io``."""
    with LogReader(path) as reader:
        log = reader.read()
        findings = reader_findings(reader) + validate_log(log)
    raise_if_fatal(findings, str(path))
    for finding in findings:
        if finding.severity in ("error", "warning"):
            _log.warning("%s: %s", path, finding)
    return log


def raise_if_fatal(findings: list[Finding], source: str) -> None:
    """Raise LogFormatError listing the fatal findings, if any."""
    fatal = [f.message for f in findings if f.severity == "fatal"]
    if fatal:
        raise LogFormatError(f"{source}: unusable calibration log: " + "; ".join(fatal))
