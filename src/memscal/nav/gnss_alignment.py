"""MEMS attitude from its own increments and GNSS velocities, with no reference attitude and
no assumption on how the unit is mounted (tens of degrees, upside down).

In-motion alignment by vector matching over windows (optimization-based alignment, Wu and
Pan 2013, IEEE TAES 49(4)): within a window starting at t0 the gyros (less their bias, from
a standstill or else fitted to the motion) give the rotation R(t) from body(t) to body(t0);
the velocity change over [t0, t] then satisfies, in NED,

    v(t) - v(t0) - g (t - t0) = C_nb0  sum R f dt      (f: specific force, FRD body)

for every GNSS epoch t in the window, and the body(t0)-to-NED rotation C_nb0 is Wahba's
problem (SVD). Gravity gives the tilt, the car's horizontal accelerations (starting,
braking, turning) the heading; a window whose horizontal velocity changes by less than
``MIN_HORIZONTAL_DV_M_S`` has no heading and takes the rotation of its nearest neighbours
(interpolated along the gyro-propagated attitude). Neglected: the rotation of the NED frame
over a window (Earth rate, 0.25 deg per minute at most) and Coriolis (3e-3 m/s^2 at 20 m/s).
The accelerometer bias shows up as a tilt error (30 mg: 1.7 deg), the gyro bias left after
the standstill as drift within a window. This is a starting point for the smoother, which
estimates the attitude with the calibration; its accuracy is what a linearization needs.

Public names: Alignment, align, estimate_time_offset, gnss_velocity_ned,
difference_half_span_s, rest_spans, rest_speed_m_s.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from memscal.io.records import GnssFixes, ImuSamples
from memscal.nav import _kernels, earth, transform
from memscal.nav.interpolate import slerp

WINDOW_S = 60.0
MIN_HORIZONTAL_DV_M_S = 3.0
REST_SPEED_M_S = 0.2       # GNSS speed below which the car stands (a standstill span)
MIN_REST_S = 10.0


@dataclass
class Alignment:
    """MEMS body(FRD)-to-NED attitude at ``time_s`` (the GNSS epochs), ``quat_bn`` (N, 4);
    ``aligned`` (N,) whether the epoch's window determined its own heading;
    ``gyro_bias_rad_s`` the bias removed (a standstill's, else the motion's, else zeros);
    ``windows``/``aligned_windows`` counts; ``rest`` the standstill spans used, s."""

    time_s: np.ndarray
    quat_bn: np.ndarray
    aligned: np.ndarray
    gyro_bias_rad_s: np.ndarray
    windows: int
    aligned_windows: int
    rest: list[tuple[float, float]]


#: Velocity noise aimed at where it comes from differenced positions, m/s.
DIFFERENCED_VELOCITY_SIGMA_M_S = 0.1
MAX_DIFFERENCE_HALF_SPAN_S = 10.0
#: Horizontal position sigma taken where the fixes report none (single point), m.
DEFAULT_POS_SIGMA_M = 1.5


def _horizontal_sigma_m(gnss: GnssFixes) -> float:
    return (float(np.median(gnss.pos_sigma_m[:, :2])) if gnss.pos_sigma_m is not None
            else DEFAULT_POS_SIGMA_M)


def difference_half_span_s(gnss: GnssFixes) -> float:
    """Half the span T of the central differences that stand in for missing receiver
    velocities, s: 0 with velocities; else the T at which sqrt(2) sigma_p / 2T is
    DIFFERENCED_VELOCITY_SIGMA_M_S (RTK at 2 cm: one fix apart; single point at 1.5 m:
    10 s), at least one fix interval."""
    if gnss.vel_ned_m_s is not None and np.all(np.isfinite(gnss.vel_ned_m_s)):
        return 0.0
    dt = float(np.median(np.diff(gnss.time_s)))
    want = np.sqrt(2.0) * _horizontal_sigma_m(gnss) / (2.0 * DIFFERENCED_VELOCITY_SIGMA_M_S)
    return float(np.clip(want, dt, MAX_DIFFERENCE_HALF_SPAN_S))


def gnss_velocity_ned(gnss: GnssFixes) -> np.ndarray:
    """NED velocity at the fixes, m/s: the receiver's where it gives one, else central
    differences of the positions over +-difference_half_span_s (the mean velocity over
    that span; local NED of each fix)."""
    half = difference_half_span_s(gnss)
    if half == 0.0:
        return gnss.vel_ned_m_s
    t = gnss.time_s
    r = transform.geodetic_to_ecef(gnss.lat_rad, gnss.lon_rad, gnss.height_m)
    lo, hi = (np.stack([np.interp(t + s, t, r[:, j]) for j in range(3)], axis=-1)
              for s in (-half, half))
    span = np.clip(t + half, t[0], t[-1]) - np.clip(t - half, t[0], t[-1])
    v_e = (hi - lo) / np.maximum(span, 1e-9)[:, None]
    c_en = transform.dcm_ecef_to_ned(gnss.lat_rad, gnss.lon_rad)
    return np.einsum("kij,kj->ki", c_en, v_e)


def rest_spans(time_s: np.ndarray, vel_ned: np.ndarray, min_s: float = MIN_REST_S,
               speed_m_s: float = REST_SPEED_M_S) -> list[tuple[float, float]]:
    """Spans of at least ``min_s`` where the horizontal GNSS speed stays below
    ``speed_m_s``, s."""
    slow = np.linalg.norm(vel_ned[:, :2], axis=1) < speed_m_s
    edges = np.flatnonzero(np.diff(np.concatenate([[0], slow.astype(int), [0]])))
    spans = []
    for a, b in zip(edges[::2], edges[1::2], strict=True):
        if time_s[b - 1] - time_s[a] >= min_s:
            spans.append((float(time_s[a]), float(time_s[b - 1])))
    return spans


def rest_speed_m_s(gnss: GnssFixes) -> float:
    """The horizontal speed below which the car stands: REST_SPEED_M_S, or four times the
    velocity noise where that is larger (velocities differenced from single-point fixes)."""
    half = difference_half_span_s(gnss)
    if half > 0.0:
        noise = np.sqrt(2.0) * _horizontal_sigma_m(gnss) / (2.0 * half)
    else:
        noise = (float(np.median(gnss.vel_sigma_m_s[:, :2])) if gnss.vel_sigma_m_s is not None
                 else 0.05)
    return max(REST_SPEED_M_S, 4.0 * noise)


def _rest_gyro_bias(mems: ImuSamples, spans) -> np.ndarray:
    """Mean gyro rate over the standstill spans (the Earth rate, <= 15 deg/h, stays in it:
    the smoother estimates the bias; this only keeps a deg/s bias from turning a window)."""
    dt = np.diff(mems.time_s, prepend=mems.time_s[0] - np.median(np.diff(mems.time_s)))
    total, span_s = np.zeros(3), 0.0
    for a, b in spans:
        sel = (mems.time_s > a + 1.0) & (mems.time_s < b - 1.0)
        total += mems.dtheta_rad[sel].sum(axis=0)
        span_s += dt[sel].sum()
    return total / span_s if span_s > 0 else np.zeros(3)


def _wahba(alpha: np.ndarray, beta: np.ndarray) -> np.ndarray:
    """Rotation C minimizing sum |beta_i - C alpha_i|^2 (Markley's SVD solution)."""
    u, _, vt = np.linalg.svd(beta.T @ alpha)
    d = np.sign(np.linalg.det(u) * np.linalg.det(vt))
    return u @ np.diag([1.0, 1.0, d]) @ vt


@dataclass
class _Integrals:
    """The MEMS data prepared for window fits: times (s, GNSS clock), attitude of body(t)
    relative to body(first sample) q (N, 4), running specific-force sum in body(0) axes f0
    (N, 3, m/s), running rotation-vector sum th (N, 3, rad, for the body rate), the
    standstill gyro bias removed (rad/s), the antenna relative to the MEMS in MEMS axes
    arm_b (m)."""

    time_s: np.ndarray
    q: np.ndarray
    f0: np.ndarray
    th: np.ndarray
    bias: np.ndarray
    arm_b: np.ndarray
    #: where the GNSS velocities are position differences over +-half_span_s, f0 is
    #: averaged over the same span (the mean velocity pairs with the mean of f0)
    half_span_s: float = 0.0
    f0_integral: np.ndarray | None = None

    def _f0(self, t: np.ndarray) -> np.ndarray:
        def interp(x, a):
            return np.stack([np.interp(x, self.time_s, a[:, j]) for j in range(3)], axis=-1)

        h = self.half_span_s
        if h == 0.0:
            return interp(t, self.f0)
        lo = np.clip(t - h, self.time_s[0], self.time_s[-1])
        hi = np.clip(t + h, self.time_s[0], self.time_s[-1])
        return ((interp(hi, self.f0_integral) - interp(lo, self.f0_integral))
                / np.maximum(hi - lo, 1e-9)[:, None])

    def at(self, t: np.ndarray):
        """(body(t) -> body(0) DCMs, the velocity sum at the antenna) at times t: f0 plus
        the lever-arm velocity body(0)-resolved, C_b0b (omega x arm), which the antenna's
        velocity changes carry on top of the MEMS's (nearest sample for the attitude,
        the rate over +-RATE_HALF_SPAN_S)."""
        i = np.clip(np.searchsorted(self.time_s, t), 0, self.time_s.size - 1)
        c = transform.quat_to_dcm(self.q[i])
        f = self._f0(t)
        if np.any(self.arm_b != 0.0):
            h = RATE_HALF_SPAN_S
            th = [np.stack([np.interp(t + s, self.time_s, self.th[:, j]) for j in range(3)],
                           axis=-1) for s in (-h, h)]
            omega = (th[1] - th[0]) / (2.0 * h)
            f = f + np.einsum("kij,kj->ki", c, np.cross(omega, self.arm_b))
        return c, f


#: Half the span over which the body rate for the lever-arm velocity is taken, s.
RATE_HALF_SPAN_S = 0.05


def _integrals(mems: ImuSamples, bias: np.ndarray, arm_b: np.ndarray,
               half_span_s: float = 0.0) -> _Integrals:
    t = mems.time_s
    dt = np.diff(t, prepend=t[0] - np.median(np.diff(t)))
    dth = np.ascontiguousarray(mems.dtheta_rad - bias * dt[:, None])
    q, f0 = _kernels.body_frame_integrals(dth, np.ascontiguousarray(mems.dvel_m_s))
    f0_int = None
    if half_span_s > 0.0:
        f0_int = np.vstack([np.zeros((1, 3)), np.cumsum(0.5 * (f0[1:] + f0[:-1])
                                                         * np.diff(t)[:, None], axis=0)])
    return _Integrals(t, q, f0, np.cumsum(dth, axis=0), bias, np.asarray(arm_b, float),
                      half_span_s, f0_int)


def _windows(tg: np.ndarray, vg: np.ndarray, g_n: np.ndarray, window_s: float):
    """GNSS epochs per window (index arrays) and, where the window's horizontal velocity
    changes enough to give a heading, its velocity-change vectors beta (else None)."""
    n_win = max(1, int(np.ceil((tg[-1] - tg[0]) / window_s)))
    win = np.minimum(((tg - tg[0]) // window_s).astype(int), n_win - 1)
    out = []
    for w in range(n_win):
        sel = np.flatnonzero(win == w)
        beta = None
        if sel.size >= 3:
            a = sel[0]
            dv = vg[sel] - vg[a] - g_n[sel] * (tg[sel] - tg[a])[:, None]
            if np.max(np.linalg.norm(dv[:, :2], axis=1)) >= MIN_HORIZONTAL_DV_M_S:
                beta = dv
        out.append((sel, beta))
    return win, out


def _misfit(ints: _Integrals, tg: np.ndarray, windows, offset_s: float) -> float:
    """Sum over the heading windows of |beta - C alpha|^2 (m/s)^2 with the MEMS data
    taken ``offset_s`` earlier than the GNSS stamps (t_mems + offset = t_gnss)."""
    _, f = ints.at(tg - offset_s)
    total = 0.0
    for sel, beta in windows:
        if beta is None:
            continue
        alpha = f[sel] - f[sel[0]]
        total += float(np.sum((beta - alpha @ _wahba(alpha, beta).T) ** 2))
    return total


def estimate_time_offset(mems: ImuSamples, gnss: GnssFixes, arm_b=(0.0, 0.0, 0.0),
                         max_offset_s: float = 0.5, step_s: float = 0.01,
                         window_s: float = WINDOW_S) -> tuple[float, float] | None:
    """(offset, sigma) in s: the offset to add to the MEMS times to put them on the GNSS
    clock (t_mems + offset = t_gnss), within +-max_offset_s, that best matches the window
    fits' velocity changes (grid of step_s, refined by a parabola through the best three);
    sigma from the misfit's curvature and its residual scatter, with one independent scalar
    per window axis (the residuals of a window share its start, so counting every epoch
    would claim far too much). None without a window that determines a heading. ``arm_b``:
    the antenna relative to the MEMS, MEMS axes, m."""
    tg, vg, g_n, ints = _prepared(mems, gnss, arm_b)
    _, windows = _windows(tg, vg, g_n, window_s)
    used = [(sel, beta) for sel, beta in windows if beta is not None]
    if not used:
        return None
    grid = np.arange(-max_offset_s, max_offset_s + 0.5 * step_s, step_s)
    cost = np.array([_misfit(ints, tg, windows, float(o)) for o in grid])
    i = int(np.clip(np.argmin(cost), 1, grid.size - 2))
    c0, c1, c2 = cost[i - 1:i + 2]
    curv = c0 - 2.0 * c1 + c2
    if not curv > 0:
        return float(grid[i]), float("inf")
    shift = float(np.clip(0.5 * (c0 - c2) / curv, -1.0, 1.0))
    hessian = curv / step_s**2                      # d2 cost / d offset2, (m/s)^2 / s^2
    scalars = sum(3 * sel.size for sel, _ in used)
    s2 = (c1 - 0.125 * curv * (2 * shift) ** 2) / scalars   # per-scalar residual variance
    sigma = float(np.sqrt(2.0 * s2 / hessian * scalars / (3 * len(used))))
    return float(grid[i] + shift * step_s), sigma


def _prepared(mems: ImuSamples, gnss: GnssFixes, arm_b):
    """GNSS epochs inside the MEMS data, their NED velocities and gravity, and the MEMS
    integrals with the gyro bias removed: the standstill's, else the motion's
    (_motion_gyro_bias)."""
    vel = gnss_velocity_ned(gnss)
    t_m = mems.time_s
    inside = (gnss.time_s >= t_m[0]) & (gnss.time_s <= t_m[-1])
    tg, vg = gnss.time_s[inside], vel[inside]
    if tg.size < 3:
        raise ValueError(f"{tg.size} GNSS fixes inside the MEMS data ({t_m[0]:.3f} .. "
                         f"{t_m[-1]:.3f} s; fixes {gnss.time_s[0]:.3f} .. "
                         f"{gnss.time_s[-1]:.3f} s): same time base?")
    lat = gnss.lat_rad[inside]
    g_n = earth.gravity_ned(lat, gnss.height_m[inside])
    half = difference_half_span_s(gnss)
    spans = rest_spans(tg, vg, speed_m_s=rest_speed_m_s(gnss))
    bias = (_rest_gyro_bias(mems, spans) if spans
            else _motion_gyro_bias(mems, tg, vg, g_n, arm_b, half))
    return tg, vg, g_n, _integrals(mems, bias, arm_b, half)


#: Windows of the gyro-bias fit without a standstill, s (short: a bias of 1 deg/s turns
#: one by 20 deg, inside what the Gauss-Newton steps recover).
BIAS_WINDOW_S = 20.0
BIAS_ITERATIONS = 8
#: Singular values of the fit below this fraction of the largest leave their direction out.
BIAS_RCOND = 0.1
#: The fitted bias is kept only if it brings the misfit below this fraction of the start.
BIAS_MIN_GAIN = 0.5


def _motion_gyro_bias(mems: ImuSamples, tg, vg, g_n, arm_b,
                      half_span_s: float = 0.0) -> np.ndarray:
    """The gyro bias (rad/s) that makes the window fits' velocity changes agree best
    (Gauss-Newton on the misfit vectors, finite differences of 1e-4 rad/s): for a log that
    never stands still; zeros where no window gives a heading."""
    _, windows = _windows(tg, vg, g_n, BIAS_WINDOW_S)
    windows = [(sel, beta) for sel, beta in windows if beta is not None]
    if not windows:
        return np.zeros(3)

    def residual(b: np.ndarray) -> np.ndarray:
        _, f = _integrals(mems, b, arm_b, half_span_s).at(tg)
        out = []
        for sel, beta in windows:
            alpha = f[sel] - f[sel[0]]
            out.append((beta - alpha @ _wahba(alpha, beta).T).ravel())
        return np.concatenate(out)

    b, h = np.zeros(3), 1e-4
    start = float(np.sum(residual(b) ** 2))
    for _ in range(BIAS_ITERATIONS):
        r = residual(b)
        jac = np.stack([(residual(b + h * e) - r) / h for e in np.eye(3)], axis=1)
        # directions the windows hardly see (often the vertical: heading drift over a
        # window is bent by the accelerometer errors as much) are left alone
        step = np.linalg.lstsq(jac, -r, rcond=BIAS_RCOND)[0]
        b = b + step
        if np.linalg.norm(step) < 1e-6:           # 0.2 deg/h
            break
    # a bias that does not explain much of the misfit is noise fitted (differenced single-
    # point velocities): none is removed then
    return b if float(np.sum(residual(b) ** 2)) < BIAS_MIN_GAIN * start else np.zeros(3)


def align(mems: ImuSamples, gnss: GnssFixes, arm_b=(0.0, 0.0, 0.0),
          window_s: float = WINDOW_S) -> Alignment:
    """MEMS attitude at the GNSS epochs inside the MEMS data (see the module docstring);
    the MEMS times must be on the GNSS clock (estimate_time_offset). ``arm_b``: the
    antenna relative to the MEMS, MEMS axes, m."""
    tg, vg, g_n, ints = _prepared(mems, gnss, arm_b)
    win, windows = _windows(tg, vg, g_n, window_s)
    n_win = len(windows)
    c_b0b, f = ints.at(tg)
    c_n0 = np.full((n_win, 3, 3), np.nan)      # body(0)-to-NED rotation of each window
    for w, (sel, beta) in enumerate(windows):
        if beta is not None:
            c_n0[w] = _wahba(f[sel] - f[sel[0]], beta)
    good = np.flatnonzero(np.isfinite(c_n0[:, 0, 0]))
    if good.size == 0:
        raise ValueError("no window of the drive accelerates, brakes or turns enough "
                         f"(horizontal velocity change >= {MIN_HORIZONTAL_DV_M_S} m/s within "
                         f"{window_s:.0f} s) to find the heading from GNSS")
    # windows without a heading of their own: the rotation interpolated between neighbours
    centers = tg[0] + (np.arange(n_win) + 0.5) * window_s
    q_n0 = transform.dcm_to_quat(c_n0[good])
    q_win = slerp(centers[good], q_n0, centers) if good.size > 1 else \
        np.repeat(q_n0, n_win, axis=0)
    q_win[good] = q_n0
    c_bn = np.einsum("kij,kjl->kil", transform.quat_to_dcm(q_win)[win], c_b0b)
    return Alignment(tg, transform.dcm_to_quat(c_bn), np.isin(win, good), ints.bias, n_win,
                     int(good.size), rest_spans(tg, vg, speed_m_s=rest_speed_m_s(gnss)))
