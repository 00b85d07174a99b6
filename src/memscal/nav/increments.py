"""IMU increments over arbitrary time intervals.

An IMU sample stamped ``time_s[k]`` holds the integral of rate (or specific force) over
``(time_s[k-1], time_s[k]]`` (records.ImuSamples). Observations of both estimators are formed
on intervals whose ends fall anywhere inside samples (keyframes at reference instants, a
stream on another oscillator, a sub-sample time offset). The running integral ``C(t)`` is
known exactly at the sample ends; between them it is interpolated by the cubic through the
four nearest ends (Lagrange on the actual, non-uniform spacing), whose error is
``O(h^4 d3w/dt3)``: 1e-10 rad for 10 ms samples in a car's turn, where splitting a sample in
proportion to time errs by up to ``h^2/8 |dw/dt|`` (1e-5 rad). Next to a gap or an end of the
stream the cubic would reach across missing data, so the interpolation is linear inside the
sample there.

A *split* sample sequence has every interval end inserted as a sample boundary: the sample
holding it is replaced by its two parts ``C(b) - C(t_start)`` and ``C(t_end) - C(b)``, which
sum to the original increment exactly. Coning and sculling corrections then run on it as on
any sequence of samples (of unequal lengths).

Public names: GAP_FACTOR, sample_spacing, cumulative, integral_at, SplitSamples, split_at,
overlaps_gap, rate_at.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: A sample longer than this many times the stream's median spacing spans a gap: its
#: increment covers the gap's time but not its motion, or samples are missing before it.
GAP_FACTOR = 1.5

#: Interval ends closer than this to a sample end, s, are taken to fall on it (no split).
ON_SAMPLE_S = 1e-7


def sample_spacing(time_s: np.ndarray) -> float:
    """Median spacing of a stream's stamps, s (the stream's own rate, whatever it declares)."""
    if time_s.size < 2:
        raise ValueError("a stream needs at least two samples to have a spacing")
    return float(np.median(np.diff(time_s)))


def cumulative(time_s: np.ndarray, inc: np.ndarray, first_dt_s: float):
    """Sample ends (N+1,) and running integral (N+1, m) of increments ``inc`` (N, m); the
    first sample covers ``first_dt_s`` before ``time_s[0]``."""
    t = np.empty(time_s.size + 1)
    t[0] = time_s[0] - first_dt_s
    t[1:] = time_s
    c = np.zeros((time_s.size + 1, inc.shape[1]))
    np.cumsum(inc, axis=0, out=c[1:])
    return t, c


def integral_at(t_c: np.ndarray, c: np.ndarray, t_query, max_dt_s: float | None = None
                ) -> np.ndarray:
    """Running integral at ``t_query`` (M,) from sample ends ``t_c`` (N+1,) and values ``c``
    (N+1, m): the cubic through the four nearest ends, or the straight line inside the
    sample where one of the three stencil samples is longer than ``max_dt_s`` (a gap) or
    the stencil would leave the stream. Queries outside [t_c[0], t_c[-1]] are an error."""
    tq = np.atleast_1d(np.asarray(t_query, float))
    if tq.size and (tq.min() < t_c[0] - ON_SAMPLE_S or tq.max() > t_c[-1] + ON_SAMPLE_S):
        raise ValueError(f"times {tq.min():.6f}..{tq.max():.6f} s lie outside the samples "
                         f"{t_c[0]:.6f}..{t_c[-1]:.6f} s")
    n = t_c.size - 1
    j = np.clip(np.searchsorted(t_c, tq, side="right") - 1, 0, n - 1)   # t_c[j] <= t < t_c[j+1]
    h = np.diff(t_c)
    lim = np.inf if max_dt_s is None else max_dt_s
    cubic = (j >= 1) & (j <= n - 2)
    jj = np.clip(j, 1, max(n - 2, 1))
    if n >= 3:
        cubic &= (h[jj - 1] <= lim) & (h[jj] <= lim) & (h[np.minimum(jj + 1, n - 1)] <= lim)
    else:
        cubic[:] = False
    # linear inside the sample
    frac = (tq - t_c[j]) / h[j]
    out = c[j] + frac[:, None] * (c[j + 1] - c[j])
    if np.any(cubic):
        # times and values relative to the sample start: the weights sum to one, and local
        # differences keep the precision of an hour's running integral (~1e3 rad)
        i0 = jj[cubic] - 1
        t_ref, c_ref = t_c[j[cubic]], c[j[cubic]]
        q = tq[cubic] - t_ref
        xs = [t_c[i0 + a] - t_ref for a in range(4)]
        out_c = np.zeros((q.size, c.shape[1]))
        for a in range(4):
            w = np.ones(q.size)
            for b in range(4):
                if b != a:
                    w *= (q - xs[b]) / (xs[a] - xs[b])
            out_c += w[:, None] * (c[i0 + a] - c_ref)
        out[cubic] = c_ref + out_c
    return out


@dataclass
class SplitSamples:
    """Samples with interval ends inserted as sample boundaries.

    time_s (N',), dtheta_rad, dvel_m_s (N', 3): end times and increments of the (possibly
    partial) samples; dt_s (N',) their lengths; index (K+1,): interval i covers samples
    ``index[i]+1 .. index[i+1]``, and sample ``index[0] = 0`` ends at the first interval
    start (only the coning/sculling 'previous sample' of the first interval); gap (N',):
    the sample (or the original sample it is a part of) spans a gap.
    """

    time_s: np.ndarray
    dtheta_rad: np.ndarray
    dvel_m_s: np.ndarray
    dt_s: np.ndarray
    index: np.ndarray
    gap: np.ndarray

    def interval_has_gap(self) -> np.ndarray:
        """(K,) bool: interval i holds a sample that spans a gap."""
        cum = np.concatenate([[0], np.cumsum(self.gap)])
        return cum[self.index[1:] + 1] - cum[self.index[:-1] + 1] > 0


def split_at(time_s: np.ndarray, dtheta_rad: np.ndarray, dvel_m_s: np.ndarray,
             first_dt_s: float, bounds_s, max_dt_s: float) -> SplitSamples:
    """The samples covering [bounds_s[0], bounds_s[-1]] (increasing interval ends, s), split
    at every bound. ``first_dt_s``: the length of sample 0; ``max_dt_s``: longer samples
    span gaps (GAP_FACTOR times the stream's spacing). The bounds must lie within the
    samples' coverage (time_s[0] - first_dt_s .. time_s[-1])."""
    b = np.asarray(bounds_s, float)
    if b.size < 1 or np.any(np.diff(b) <= 0):
        raise ValueError("interval ends must increase")
    n = time_s.size
    t_start = time_s[0] - first_dt_s
    if b[0] < t_start - ON_SAMPLE_S or b[-1] > time_s[-1] + ON_SAMPLE_S:
        raise ValueError(f"interval ends {b[0]:.6f}..{b[-1]:.6f} s lie outside the samples "
                         f"{t_start:.6f}..{time_s[-1]:.6f} s")
    # work on the samples around the bounds only (a window of the stream): j0 holds b[0].
    # Sample ends [t_start, time_s...] searched without building them (a copy of the whole
    # stream per call made a streamed log's cost quadratic in its length)
    def end_index(x: float) -> int:
        return int(x > t_start) + int(np.searchsorted(time_s, x, side="left"))
    j0 = int(np.clip(end_index(b[0] - ON_SAMPLE_S) - 1, 0, n - 1))
    j1 = int(np.clip(end_index(b[-1] + ON_SAMPLE_S) - 1, 0, n - 1))
    lo, hi = max(j0 - 2, 0), min(j1 + 3, n)          # samples lo..hi-1, stencil margins
    t_c, c = cumulative(time_s[lo:hi], np.hstack([dtheta_rad[lo:hi], dvel_m_s[lo:hi]]),
                        first_dt_s if lo == 0 else time_s[lo] - time_s[lo - 1])
    # each bound on a sample end, or inserted
    k = np.searchsorted(t_c, b)
    k_lo = np.clip(k - 1, 0, t_c.size - 1)
    k_hi = np.clip(k, 0, t_c.size - 1)
    near_lo = np.abs(t_c[k_lo] - b) <= ON_SAMPLE_S
    near_hi = np.abs(t_c[k_hi] - b) <= ON_SAMPLE_S
    on_end = np.where(near_hi, k_hi, np.where(near_lo, k_lo, -1))
    new = on_end < 0
    grid_t = np.concatenate([t_c, b[new]])
    order = np.argsort(grid_t, kind="mergesort")
    grid_t = grid_t[order]
    grid_c = np.concatenate([c, integral_at(t_c, c, b[new], max_dt_s)])[order]
    pos = np.empty(grid_t.size, np.int64)
    pos[order] = np.arange(grid_t.size)
    b_grid = np.empty(b.size, np.int64)
    b_grid[~new] = pos[on_end[~new]]
    b_grid[new] = pos[t_c.size + np.arange(int(new.sum()))]
    # original sample of every grid interval: gap where that sample is too long
    orig = np.searchsorted(t_c, grid_t[1:], side="left") - 1
    h = np.diff(t_c)
    gap = h[np.clip(orig, 0, h.size - 1)] > max_dt_s
    # keep the grid from the sample ending at b[0] on: element 0 is the part before b[0]
    first = int(b_grid[0])
    last = int(b_grid[-1])
    s0 = max(first - 1, 0)
    inc = np.diff(grid_c[s0:last + 1], axis=0)
    t_out = grid_t[s0 + 1:last + 1]
    dt = np.diff(grid_t[s0:last + 1])
    if first == 0:
        # b[0] sits on the start of the stream: no sample before it; a zero-length
        # 'previous sample' makes the coning terms of the first interval vanish
        inc = np.vstack([np.zeros((1, inc.shape[1])), inc])
        t_out = np.concatenate([[grid_t[0]], t_out])
        dt = np.concatenate([[0.0], dt])
        gap_out = np.concatenate([[False], gap[:last]])
        index = b_grid
    else:
        gap_out = gap[s0:last]
        index = b_grid - first
    return SplitSamples(t_out, inc[:, :3], inc[:, 3:], dt, index.astype(np.int64), gap_out)


def overlaps_gap(time_s: np.ndarray, first_dt_s: float, max_dt_s: float, t_a, t_b
                 ) -> np.ndarray:
    """Whether each interval (t_a, t_b] shares time with a sample longer than max_dt_s
    (a gap), or reaches outside the samples."""
    ends = np.concatenate([[time_s[0] - first_dt_s], time_s])
    gap = np.diff(ends) > max_dt_s
    cum = np.concatenate([[0], np.cumsum(gap)])
    a, b = np.asarray(t_a, float), np.asarray(t_b, float)
    lo = np.searchsorted(ends[1:], a, side="right")      # first sample ending after a
    hi = np.searchsorted(ends[:-1], b, side="left")      # one past the last starting before b
    outside = (a < ends[0] - ON_SAMPLE_S) | (b > ends[-1] + ON_SAMPLE_S)
    return outside | (cum[np.maximum(hi, lo)] - cum[lo] > 0)


def rate_at(time_s: np.ndarray, inc: np.ndarray, first_dt_s: float, t_query,
            half_width_s: float, max_dt_s: float | None = None) -> np.ndarray:
    """Mean rate (M, m) over [t - half_width, t + half_width] around each query, from the
    interpolated running integral (clipped to the stream's coverage)."""
    t_c, c = cumulative(time_s, inc, first_dt_s)
    tq = np.asarray(t_query, float)
    a = np.clip(tq - half_width_s, t_c[0], t_c[-1])
    b = np.clip(tq + half_width_s, t_c[0], t_c[-1])
    span = np.maximum(b - a, 1e-12)
    return (integral_at(t_c, c, b, max_dt_s) - integral_at(t_c, c, a, max_dt_s)) / span[:, None]
