"""Sample instants of an IMU stream on the reference's clock.

A logger stamps IMU samples when they reach it, so the stamps jitter (USB and serial
latency, scheduling); the sampling itself is driven by the IMU's oscillator, which is steady
over seconds. Where the samples can be numbered -- by the log's sample counter, or by
counting sample periods between stamps where the stamps are regular enough for that to be
unambiguous -- the stamps are **regularized**: time is taken as a smooth function of the
sample number, fitted by local linear regression (tricube weights over +-HALF_WINDOW_S)
through the medians of BLOCK_S blocks of ``stamp - period * number``. Medians make the fit
robust to delayed stamps; a local fit follows an oscillator whose rate drifts with
temperature. Stamps that already lie on such a curve (residual jitter below
REGULAR_JITTER_S) are kept as logged, so clean logs pass unchanged.

Then the declared clock offset (``LogMetadata.mems_time_offset_s``: ``t_mems + offset =
t_reference``) is added. This module is the one place where either happens: the smoother
streams its MEMS and reference IMU records through a SampleClock, whole-log users go through
``CalibrationLog.on_reference_clock``, which uses the same class.

Public names: HALF_WINDOW_S, BLOCK_S, REGULAR_JITTER_S, DECIDE_S, StampAssessment,
assess_stamps, number_by_stamps, unwrap_counter, ClockReport, SampleClock, on_clock.
"""

from __future__ import annotations

import itertools
from dataclasses import asdict, dataclass

import numpy as np

from memscal.io.records import ImuSamples

#: Half width of the local regression window, s.
HALF_WINDOW_S = 10.0
#: Length of the blocks whose medians the regression goes through, s.
BLOCK_S = 1.0
#: Stamps whose scatter about the fitted curve is below this are kept as logged, s.
REGULAR_JITTER_S = 1e-6
#: Without a counter, samples are numbered from stamps only if at most this fraction of
#: the steps lies more than a quarter period from a whole number of periods.
AMBIGUOUS_STEPS = 1e-3


#: Stamps that decide whether a stream is regularized: two windows and some, s.
DECIDE_S = 2.0 * HALF_WINDOW_S + 3.0 * BLOCK_S


@dataclass
class StampAssessment:
    """mode "fit" (regularize) or "pass" (keep as logged); the stream's sample period and
    the stamps' robust scatter about a straight line through the sample numbers, s."""

    mode: str
    period_s: float | None
    jitter_rms_s: float | None
    note: str


def number_by_stamps(time_s: np.ndarray, period_s: float, first: int = 0) -> np.ndarray:
    """Sample numbers from whole periods between stamps (at least one per step)."""
    steps = np.maximum(np.rint(np.diff(time_s) / period_s), 1).astype(np.int64)
    return first + np.concatenate([[0], np.cumsum(steps)])


def unwrap_counter(counter: np.ndarray) -> np.ndarray:
    """Sample numbers from a uint32 device counter that wraps (relative to its first)."""
    steps = (np.diff(counter.astype(np.int64))) % (1 << 32)
    return np.concatenate([[0], np.cumsum(steps)])


def assess_stamps(time_s: np.ndarray, numbers: np.ndarray, numbered_by: str
                  ) -> StampAssessment:
    """Whether a stream's stamps (its first DECIDE_S) are regularized, from how they scatter
    about the line through their sample numbers (a counter's, or counted periods)."""
    t, n = time_s, numbers
    one = np.diff(n) == 1
    if one.sum() < 10:
        return StampAssessment("pass", None, None, "too few samples to fit the stamps: kept "
                               "as logged")
    period = float(np.median(np.diff(t)[one]))
    if numbered_by == "stamps":
        ratio = np.diff(t) / period
        if np.mean(np.abs(ratio - np.rint(ratio)) > 0.25) > AMBIGUOUS_STEPS:
            jit = float(1.4826 * np.median(np.abs(np.diff(t)[one] - period)) / np.sqrt(2.0))
            return StampAssessment(
                "pass", period, jit, f"stamps jitter by ~{jit * 1e3:.2f} ms and the log has "
                "no sample counter to number the samples by: stamps used as logged")
        n = number_by_stamps(t, period, int(n[0]))
    # scatter about a straight line (an oscillator is linear over half a minute)
    x = (n - n[0]).astype(float)
    res = t - t[0] - np.polyval(np.polyfit(x, t - t[0], 1), x)
    jitter = float(1.4826 * np.median(np.abs(res - np.median(res))))
    if jitter < REGULAR_JITTER_S:
        return StampAssessment("pass", period, jitter, "stamps regular (scatter below 1 us): "
                               "kept as logged")
    return StampAssessment("fit", period, jitter, f"stamps scatter {jitter * 1e3:.3f} ms RMS: "
                           f"regularized against the sample {numbered_by}")


@dataclass
class ClockReport:
    """What was done to a stream's stamps (all times in s)."""

    stream: str
    regularized: bool = False
    numbered_by: str | None = None        # "counter", "stamps" or None
    jitter_rms_s: float | None = None     # robust scatter of the stamps about the fit
    max_correction_s: float | None = None
    dropped_samples: int = 0              # counter steps > 1 (or whole missing periods)
    counter_resets: int = 0
    offset_s: float = 0.0
    samples: int = 0
    note: str = ""

    def to_json(self) -> dict:
        return asdict(self)


class SampleClock:
    """Puts the samples of one IMU stream on the reference clock, as they stream in.

    ``push(rec)`` returns the samples whose instants are final (None while a regression
    window is still open: up to HALF_WINDOW_S + 2 BLOCK_S behind the newest sample);
    ``flush()`` returns the rest. Fields other than ``time_s`` pass unchanged.
    """

    def __init__(self, nominal_rate_hz: float, offset_s: float | None = 0.0,
                 regularize: bool = True, stream: str = "MEMS"):
        self.nominal_dt = 1.0 / float(nominal_rate_hz)
        self.offset = float(offset_s or 0.0)
        self.regularize = regularize
        self.report = ClockReport(stream, offset_s=self.offset)
        self._pending: list[ImuSamples] = []
        self._mode: str | None = None if regularize else "pass"
        self._new_segment()
        self._residuals: list[np.ndarray] = []

    # ------------------------------------------------------------------ streaming
    def push(self, rec: ImuSamples | None) -> ImuSamples | None:
        if rec is None or len(rec) == 0:
            return None
        self.report.samples += len(rec)
        if self._mode == "pass":
            return self._shifted(rec)
        out = []
        for part in self._split_at_resets(rec):
            if part is None:                    # a counter reset: close the segment
                out.append(self._drain(final=True))
                self._new_segment()
                self.report.counter_resets += 1
                continue
            self._pending.append(part)
            out.append(self._drain(final=False))
        return ImuSamples.concat([o for o in out if o is not None])

    def flush(self) -> ImuSamples | None:
        out = self._drain(final=True)
        self._finish_report()
        return out

    # ------------------------------------------------------------------ internals
    def _new_segment(self) -> None:
        self._last_counter: int | None = None
        self._last_time: float | None = None
        self._n_last = -1
        self._numbers: list[np.ndarray] = []     # sample numbers of the pending samples
        self._period: float | None = None
        self._n0 = 0
        self._blocks: dict[int, tuple[float, float, int]] = {}   # id -> (centre, median, n)
        self._fit: dict[int, tuple[float, float]] = {}           # id -> (alpha, beta)
        self._complete = -1                                      # blocks < this are complete
        if self._mode != "pass":
            self._mode = None if self.regularize else "pass"

    def _shifted(self, rec: ImuSamples, time_s: np.ndarray | None = None) -> ImuSamples:
        """The record with times ``time_s`` (default its own) plus the offset."""
        if time_s is None and not self.offset:
            return rec
        t = rec.time_s if time_s is None else time_s
        return ImuSamples(t + self.offset if self.offset else t, rec.dtheta_rad, rec.dvel_m_s,
                          rec.temperature_c, rec.counter)

    def _split_at_resets(self, rec: ImuSamples):
        """The record in pieces between counter resets (None marks a reset), numbering the
        samples of each piece."""
        n = len(rec)
        if rec.counter is not None:
            c = rec.counter.astype(np.int64)
            prev = self._last_counter
            steps = np.empty(n, np.int64)
            steps[1:] = (c[1:] - c[:-1]) % (1 << 32)
            steps[0] = 1 if prev is None else (c[0] - prev) % (1 << 32)
            reset = (steps == 0) | (steps >= 1 << 31)
            if prev is None:
                reset[0] = False
            self._last_counter = int(c[-1])
            by = "counter"
        else:
            steps = np.ones(n, np.int64)
            reset = np.zeros(n, bool)
            by = "stamps"
        cuts = [0, *np.flatnonzero(reset).tolist(), n]
        for a, b in itertools.pairwise(cuts):
            if a > 0 and reset[a]:
                yield None
            if b > a:
                part = rec.slice(a, b)
                st = steps[a:b].copy()
                if a > 0 and reset[a]:
                    st[0] = 1
                self._numbers.append(self._number(part, st, by))
                yield part

    def _number(self, part: ImuSamples, steps: np.ndarray, by: str) -> np.ndarray:
        """Sample numbers of a piece: counter steps, or whole periods between stamps."""
        if by == "stamps":
            dt = np.diff(part.time_s, prepend=np.nan if self._last_time is None
                         else self._last_time)
            steps = np.maximum(np.rint(dt / (self._period or self.nominal_dt)), 1)
            steps[np.isnan(dt)] = 1
            steps = steps.astype(np.int64)
        else:
            self.report.dropped_samples += int(np.sum(steps[steps > 1] - 1))
        self._last_time = float(part.time_s[-1])
        if self._n_last < 0:
            steps = steps.copy()
            steps[0] = 0
        n = self._n_last + (self._n_last < 0) + np.cumsum(steps)
        self._n_last = int(n[-1])
        if self.report.numbered_by is None:
            self.report.numbered_by = by
        return n

    def _decide(self, t: np.ndarray, n: np.ndarray, final: bool) -> bool:
        """Choose between regularizing and passing the stamps through, once DECIDE_S of
        data are in (or the stream ended): the same data decide, streamed or not."""
        if t[-1] - t[0] < DECIDE_S and not final:
            return False
        r = self.report
        k = int(np.searchsorted(t, t[0] + DECIDE_S))
        a = assess_stamps(t[:k], n[:k], r.numbered_by)
        r.jitter_rms_s, r.note = a.jitter_rms_s, a.note
        self._mode = a.mode
        if a.mode == "pass":
            return True
        self._period = a.period_s
        if r.numbered_by == "stamps":
            pending = ImuSamples.concat(self._pending)
            self._numbers = [number_by_stamps(pending.time_s, a.period_s, int(n[0]))]
            self._n_last = int(self._numbers[0][-1])
        self._n0 = int(n[0])
        r.regularized = True
        return True

    def _drain(self, final: bool) -> ImuSamples | None:
        if not self._pending:
            return None
        rec = ImuSamples.concat(self._pending)
        n = np.concatenate(self._numbers)
        if self._mode is None:
            if not self._decide(rec.time_s, n, final):
                return None
            n = np.concatenate(self._numbers)
        if self._mode == "pass":
            self._pending, self._numbers = [], []
            return self._shifted(rec)
        block = max(1, round(BLOCK_S / self._period))
        bid = (n - self._n0) // block
        y = rec.time_s - self._period * (n - self._n0)
        # blocks complete: all but the newest (unless final)
        last_complete = int(bid[-1]) if final else int(bid[-1]) - 1
        for b in range(self._complete + 1, last_complete + 1):
            sel = bid == b
            if np.any(sel):
                self._blocks[b] = (float(np.mean(n[sel] - self._n0)), float(np.median(y[sel])),
                                   int(sel.sum()))
        self._complete = max(self._complete, last_complete)
        m = max(1, round(HALF_WINDOW_S / BLOCK_S))
        # blocks whose samples are final: their neighbours' fits are known
        ready = int(bid[-1]) if final else self._complete - m - 1
        emit = bid <= ready
        if not np.any(emit):
            return None
        need = range(int(bid[emit][0]) - 1, ready + 2)
        for b in need:
            if b in self._blocks and b not in self._fit:
                self._fit[b] = self._local_fit(b, m)
        ids = sorted(b for b in self._fit if b in self._blocks)
        centres = np.array([self._blocks[b][0] for b in ids])
        alpha = np.array([self._fit[b][0] for b in ids])
        beta = np.array([self._fit[b][1] for b in ids])
        x = (n[emit] - self._n0).astype(float)
        a = np.interp(x, centres, alpha)
        lo, hi = x < centres[0], x > centres[-1]
        a[lo] = alpha[0] + beta[0] * (x[lo] - centres[0])
        a[hi] = alpha[-1] + beta[-1] * (x[hi] - centres[-1])
        t_fit = self._period * x + a
        raw = rec.time_s[emit]
        resid = raw - t_fit
        self._residuals.append(resid)
        out = rec.slice(0, int(emit.sum()))
        keep = ~emit
        self._pending = [rec.slice(int(emit.sum()), len(rec))] if keep.any() else []
        self._numbers = [n[keep]] if keep.any() else []
        for b in [b for b in self._fit if b < ready - 2 * m - 2]:
            del self._fit[b]
            self._blocks.pop(b, None)
        return self._shifted(out, t_fit)

    def _local_fit(self, b: int, m: int) -> tuple[float, float]:
        """alpha, beta of the tricube-weighted line through the block medians around b."""
        c0 = self._blocks[b][0]
        ids = [k for k in range(b - m, b + m + 1) if k in self._blocks]
        x = np.array([self._blocks[k][0] for k in ids]) - c0
        y = np.array([self._blocks[k][1] for k in ids])
        span = (m + 1) * max(1, round(BLOCK_S / self._period))
        w = (1.0 - np.minimum(np.abs(x) / span, 1.0) ** 3) ** 3
        sw = w.sum()
        xm = (w * x).sum() / sw
        ym = (w * y).sum() / sw
        sxx = (w * (x - xm) ** 2).sum()
        beta = 0.0 if sxx <= 0 else float((w * (x - xm) * (y - ym)).sum() / sxx)
        return float(ym - beta * xm), beta

    def _finish_report(self) -> None:
        r = self.report
        if r.regularized and self._residuals:
            res = np.concatenate(self._residuals)
            r.jitter_rms_s = float(1.4826 * np.median(np.abs(res - np.median(res))))
            r.max_correction_s = float(np.max(np.abs(res)))
            r.note = (f"stamps regularized against the sample {r.numbered_by}: "
                      f"{r.jitter_rms_s * 1e3:.3f} ms RMS scatter removed")


def on_clock(rec: ImuSamples, nominal_rate_hz: float, offset_s: float | None = 0.0,
             regularize: bool = True, stream: str = "MEMS") -> tuple[ImuSamples, ClockReport]:
    """A whole record on the reference clock (SampleClock over it at once)."""
    clock = SampleClock(nominal_rate_hz, offset_s, regularize, stream)
    head = clock.push(rec)
    tail = clock.flush()
    return ImuSamples.concat([head, tail]), clock.report
