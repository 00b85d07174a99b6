"""Car trajectories as smooth analytic functions of time.

A vehicle is described by three controls, each C3-smooth piecewise in time: speed along the
track ``v`` (m/s), heading of the track ``psi`` (rad, from north towards east) and road grade
angle ``gamma`` (rad, positive uphill). The body (FRD) attitude follows the track, with
suspension pitch under longitudinal acceleration and body roll under lateral acceleration::

    v_ned = v [cos(gamma) cos(psi), cos(gamma) sin(psi), -sin(gamma)]
    roll  = -K_ROLL * v * dpsi/dt          (body rolls out of the turn)
    pitch = gamma + K_PITCH * dv/dt        (nose up when accelerating)
    yaw   = psi

Every quantity comes with its analytic time derivatives, so that the IMU simulator can
integrate true rates and specific force by quadrature (memscal.sim.imu).

``AgileKinematics`` (``make_agile``) is handheld or drone-like motion instead of a car's:
sums of sinusoids in NED position and in the Euler angles, gated by C3 smooth stops.

Public names: SmoothSteps, Kinematics, CarKinematics, DriveKinematics, ConstantTurnKinematics,
AgileKinematics, make_drive, make_agile, Drive.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field

import numpy as np

#: Body roll per lateral acceleration, rad per m/s^2 (~3.4 deg per g: a saloon car).
K_ROLL = 0.006
#: Body pitch per longitudinal acceleration, rad per m/s^2 (~1.7 deg per g).
K_PITCH = 0.003


def _septic(x):
    """C3 smoothstep S(x) = 35x^4 - 84x^5 + 70x^6 - 20x^7 and its first three derivatives."""
    x = np.clip(x, 0.0, 1.0)
    x2 = x * x
    x3 = x2 * x
    s = x3 * x * (35.0 - 84.0 * x + 70.0 * x2 - 20.0 * x3)
    omx = 1.0 - x
    d1 = 140.0 * x3 * omx**3
    d2 = 420.0 * x2 * omx**2 * (1.0 - 2.0 * x)
    d3 = 840.0 * x * omx * (1.0 - 5.0 * x + 5.0 * x2)
    return s, d1, d2, d3


class SmoothSteps:
    """A scalar signal: ``value0`` plus non-overlapping C3 steps of size ``deltas[i]`` that
    start at ``starts[i]`` and last ``durations[i]`` seconds."""

    def __init__(self, value0: float, starts, durations, deltas):
        self.value0 = float(value0)
        self.starts = np.asarray(starts, dtype=float)
        self.durations = np.asarray(durations, dtype=float)
        self.deltas = np.asarray(deltas, dtype=float)
        order = np.argsort(self.starts)
        self.starts, self.durations, self.deltas = (
            self.starts[order], self.durations[order], self.deltas[order])
        ends = self.starts + self.durations
        if np.any(self.durations <= 0) or np.any(ends[:-1] > self.starts[1:] + 1e-9):
            raise ValueError("steps must have positive durations and must not overlap")
        self._before = self.value0 + np.concatenate([[0.0], np.cumsum(self.deltas)])

    def evaluate(self, t):
        """Value and its first three time derivatives at t (arrays like t)."""
        t = np.asarray(t, dtype=float)
        if self.starts.size == 0:
            z = np.zeros_like(t)
            return z + self.value0, z, z, z
        i = np.searchsorted(self.starts, t, side="right") - 1
        active = i >= 0
        ic = np.maximum(i, 0)
        dur = self.durations[ic]
        x = np.where(active, (t - self.starts[ic]) / dur, 0.0)
        s, d1, d2, d3 = _septic(x)
        amp = np.where(active, self.deltas[ic], 0.0)
        base = np.where(active, self._before[ic], self.value0)
        return base + amp * s, amp * d1 / dur, amp * d2 / dur**2, amp * d3 / dur**3


class Kinematics(ABC):
    """Interface of a motion: what memscal.sim.imu integrates, at times t (arrays like t)."""

    @abstractmethod
    def vehicle(self, t) -> dict[str, np.ndarray]:
        """NED velocity (m/s), its time derivative (m/s^2), Euler angles body to NED (roll,
        pitch, yaw, rad) and their rates (rad/s): keys vel_ned, acc_ned, euler, euler_rate."""


class CarKinematics(Kinematics):
    """A car: speed, heading and grade (the controls) with a suspension's pitch and roll."""

    @abstractmethod
    def controls(self, t):
        """Return (v, dv, ddv, psi, dpsi, ddpsi, gamma, dgamma)."""

    def vehicle(self, t) -> dict[str, np.ndarray]:
        """NED velocity, its time derivative, Euler angles (roll, pitch, yaw) and their rates."""
        v, dv, ddv, psi, dpsi, ddpsi, gam, dgam = self.controls(t)
        cg, sg, cp, sp = np.cos(gam), np.sin(gam), np.cos(psi), np.sin(psi)
        dirn = np.stack([cg * cp, cg * sp, -sg], axis=-1)
        ddir = np.stack([-sg * dgam * cp - cg * sp * dpsi, -sg * dgam * sp + cg * cp * dpsi,
                         -cg * dgam], axis=-1)
        vel = v[..., None] * dirn
        acc = dv[..., None] * dirn + v[..., None] * ddir
        roll = -K_ROLL * v * dpsi
        droll = -K_ROLL * (dv * dpsi + v * ddpsi)
        pitch = gam + K_PITCH * dv
        dpitch = dgam + K_PITCH * ddv
        euler = np.stack([roll, pitch, psi], axis=-1)
        deuler = np.stack([droll, dpitch, dpsi], axis=-1)
        return {"vel_ned": vel, "acc_ned": acc, "euler": euler, "euler_rate": deuler}


@dataclass
class DriveKinematics(CarKinematics):
    """A drive given by SmoothSteps of speed, heading and grade."""

    speed: SmoothSteps
    heading: SmoothSteps
    grade: SmoothSteps

    def controls(self, t):
        v, dv, ddv, _ = self.speed.evaluate(t)
        psi, dpsi, ddpsi, _ = self.heading.evaluate(t)
        gam, dgam, _, _ = self.grade.evaluate(t)
        return v, dv, ddv, psi, dpsi, ddpsi, gam, dgam


@dataclass
class ConstantTurnKinematics(CarKinematics):
    """Constant speed (m/s) and constant turn rate (rad/s) on level ground: a circle."""

    speed_m_s: float
    turn_rate_rad_s: float
    heading0_rad: float = 0.0

    def controls(self, t):
        t = np.asarray(t, dtype=float)
        z = np.zeros_like(t)
        return (z + self.speed_m_s, z, z, self.heading0_rad + self.turn_rate_rad_s * t,
                z + self.turn_rate_rad_s, z, z, z)


def _septic_integral(x):
    """Integral of the septic smoothstep from 0 to x in [0, 1]: 7x^5 - 14x^6 + 10x^7 - 2.5x^8."""
    return x**5 * (7.0 - 14.0 * x + 10.0 * x * x - 2.5 * x**3)


@dataclass
class AgileKinematics(Kinematics):
    """Handheld or drone-like motion: NED position and Euler angles are sums of sinusoids of
    a *motion time* ``s(t)`` whose rate ``m = ds/dt`` is 1 while moving and 0 at rest, with
    C3 septic ramps of ``blend_s`` seconds in and out of each motion span
    ``[move_starts[i], move_ends[i]]`` (s). At rest the velocity, acceleration and Euler rates
    are exactly zero and the attitude is constant; in between::

        p_n(t)   = sum_k A_k [sin(w_k s + phi_k) - sin(phi_k)]     (m, NED, from the start)
        euler(t) = euler0 + yaw_drift s e_yaw + sum_k A_k sin(w_k s + phi_k)   (rad)
        v_n = p_n'(s) m,  a_n = p_n''(s) m^2 + p_n'(s) dm/dt,  euler rate = euler'(s) m

    ``amp``, ``omega`` (rad per second of motion time) and ``phase`` are (6, K) arrays for the
    channels north, east, down (m) and roll, pitch, yaw (rad, body FRD to NED); ``euler0``
    (rad, (3,)) and ``yaw_drift_rad_s`` are the attitude's offsets and mean yaw rate.
    ``controls`` does not apply (no track to follow): ``vehicle`` is overridden."""

    move_starts: np.ndarray
    move_ends: np.ndarray
    blend_s: float
    amp: np.ndarray
    omega: np.ndarray
    phase: np.ndarray
    euler0: np.ndarray
    yaw_drift_rad_s: float = 0.0

    def __post_init__(self):
        a, b = np.asarray(self.move_starts, float), np.asarray(self.move_ends, float)
        if np.any(b - a < 2.0 * self.blend_s) or np.any(b[:-1] > a[1:]):
            raise ValueError("motion spans must be ordered and at least two blends long")
        # gate steps: +1 over [a, a + blend], -1 over [b - blend, b]
        self._starts = np.ravel(np.stack([a, b - self.blend_s], axis=-1))
        self._delta = np.tile([1.0, -1.0], a.size)
        m_before = np.tile([0.0, 1.0], a.size)
        s_start = np.zeros(self._starts.size)
        for k in range(1, s_start.size):
            # motion time gained over step k-1 (0.5 blend) and the gap after it
            gap = self._starts[k] - self._starts[k - 1] - self.blend_s
            s_start[k] = s_start[k - 1] + 0.5 * self.blend_s + m_before[k] * gap
        self._m_before, self._s_start = m_before, s_start

    def gate(self, t):
        """Motion rate m (-), its time derivative (1/s) and the motion time s (s) at t."""
        t = np.asarray(t, dtype=float)
        if self._starts.size == 0:
            z = np.zeros_like(t)
            return z, z, z
        i = np.searchsorted(self._starts, t, side="right") - 1
        ic = np.maximum(i, 0)
        x = (t - self._starts[ic]) / self.blend_s
        ramp = (i >= 0) & (x < 1.0)
        done = (i >= 0) & ~ramp
        xr = np.where(ramp, x, 0.0)
        sm, d1, _, _ = _septic(xr)
        delta, m0, s0 = self._delta[ic], self._m_before[ic], self._s_start[ic]
        m_after = m0 + delta
        m = np.where(ramp, m0 + delta * sm, np.where(done, m_after, 0.0))
        dm = np.where(ramp, delta * d1 / self.blend_s, 0.0)
        s_ramp = s0 + self.blend_s * (m0 * xr + delta * _septic_integral(xr))
        s_done = s0 + self.blend_s * (m0 + 0.5 * delta) + m_after * (
            t - self._starts[ic] - self.blend_s)
        s = np.where(ramp, s_ramp, np.where(done, s_done, 0.0))
        return m, dm, s

    def _channels(self, s):
        """Sums of sinusoids f, f', f'' (per second of motion time), each (..., 6)."""
        arg = s[..., None, None] * self.omega + self.phase
        sn, cs = np.sin(arg), np.cos(arg)
        f = np.sum(self.amp * sn, axis=-1)
        f1 = np.sum(self.amp * self.omega * cs, axis=-1)
        f2 = -np.sum(self.amp * self.omega**2 * sn, axis=-1)
        return f, f1, f2

    def displacement_ned(self, t) -> np.ndarray:
        """NED displacement from the start (m) at t, (..., 3): the integral of vel_ned."""
        _, _, s = self.gate(t)
        f, _, _ = self._channels(s)
        return f[..., :3] - np.sum(self.amp[:3] * np.sin(self.phase[:3]), axis=-1)

    def vehicle(self, t) -> dict[str, np.ndarray]:
        """NED velocity (m/s) and acceleration (m/s^2), Euler angles (rad) and rates (rad/s)."""
        m, dm, s = self.gate(t)
        f, f1, f2 = self._channels(s)
        m_, dm_ = m[..., None], dm[..., None]
        drift = np.array([0.0, 0.0, self.yaw_drift_rad_s])
        return {"vel_ned": f1[..., :3] * m_,
                "acc_ned": f2[..., :3] * m_**2 + f1[..., :3] * dm_,
                "euler": np.asarray(self.euler0, float) + f[..., 3:] + s[..., None] * drift,
                "euler_rate": (f1[..., 3:] + drift) * m_}


@dataclass
class Drive:
    """A drive scenario: kinematics plus its timeline (s) and the stationary intervals."""

    kinematics: Kinematics
    duration_s: float
    stationary_end_s: float
    stops: list[tuple[float, float]] = field(default_factory=list)


def make_drive(rng: np.random.Generator, driving_s: float = 3600.0,
               stationary_s: float = 740.0, heading0_rad: float | None = None) -> Drive:
    """A car drive following the paper's timeline: stationary for ``stationary_s`` (coarse and
    fine alignment), then ``driving_s`` of driving from A to B: legs of acceleration, cruising
    with left and right turns about the route's bearing, hills, braking and stops. Event
    times are whole multiples of 0.05 s, so they fall on sample boundaries at any rate that
    divides 20 Hz."""
    q = 0.05

    def snap(x):
        return float(np.round(x / q) * q)

    end = stationary_s + driving_s
    sp_starts, sp_durs, sp_deltas = [], [], []
    hd_starts, hd_durs, hd_deltas = [], [], []
    gr_starts, gr_durs, gr_deltas = [], [], []
    stops = [(0.0, stationary_s)]
    t = stationary_s
    if heading0_rad is None:
        heading0_rad = rng.uniform(-np.pi, np.pi)
    # a one-way trip: turns both ways around a route bearing, as a drive from A to B
    bearing = heading = heading0_rad
    grade = 0.0
    while t < end - 30.0:
        cruise = rng.uniform(6.0, 22.0)
        t_acc = snap(max(cruise / rng.uniform(1.0, 2.5), 3.0))
        brake_a = rng.uniform(1.5, 3.5)
        t_brk = snap(max(cruise / brake_a, 3.0))
        leg = snap(rng.uniform(90.0, 420.0))
        stop = snap(rng.uniform(8.0, 45.0))
        if t + t_acc + leg + t_brk > end - 5.0:
            leg = snap(max(end - 5.0 - t - t_acc - t_brk, 10.0))
        sp_starts.append(t)
        sp_durs.append(t_acc)
        sp_deltas.append(cruise)
        move_start, move_end = t, t + t_acc + leg + t_brk
        # turns while cruising (not during the acceleration/braking steps of speed)
        tc = t + t_acc + snap(rng.uniform(3.0, 15.0))
        cruise_end = t + t_acc + leg
        while True:
            angle = rng.choice([np.pi / 2, np.pi / 2, np.pi / 4, np.pi / 6, np.pi / 3])
            # left or right at random, but never more than 100 deg off the route's bearing
            angle *= rng.choice([-1.0, 1.0])
            if abs(heading + angle - bearing) > np.deg2rad(100.0):
                angle = -angle
            a_lat = rng.uniform(1.0, 3.0)
            # peak turn rate of the septic step is 35/16 |angle| / T; keep v*rate <= a_lat
            t_turn = snap(max(35.0 / 16.0 * abs(angle) * cruise / a_lat, 4.0))
            if tc + t_turn > cruise_end - 2.0:
                break
            hd_starts.append(tc)
            hd_durs.append(t_turn)
            hd_deltas.append(angle)
            heading += angle
            tc += t_turn + snap(rng.uniform(5.0, 40.0))
        # hills: grade changes while moving, back to level (a 6 s step) before braking ends
        tg = move_start + snap(rng.uniform(5.0, 30.0))
        while True:
            t_gr = snap(rng.uniform(6.0, 15.0))
            if tg + t_gr + 16.0 > move_end:
                break
            new_grade = rng.uniform(-0.06, 0.06) if rng.random() < 0.7 else 0.0
            gr_starts.append(tg)
            gr_durs.append(t_gr)
            gr_deltas.append(new_grade - grade)
            grade = new_grade
            tg += t_gr + snap(rng.uniform(15.0, 90.0))
        if grade != 0.0:
            gr_starts.append(max(min(tg, move_end - 11.0), gr_starts[-1] + gr_durs[-1]))
            gr_durs.append(6.0)
            gr_deltas.append(-grade)
            grade = 0.0
        sp_starts.append(t + t_acc + leg)
        sp_durs.append(t_brk)
        sp_deltas.append(-cruise)
        t = move_end
        stops.append((t, min(t + stop, end)))
        t += stop
    kin = DriveKinematics(SmoothSteps(0.0, sp_starts, sp_durs, sp_deltas),
                          SmoothSteps(heading0_rad, hd_starts, hd_durs, hd_deltas),
                          SmoothSteps(0.0, gr_starts, gr_durs, gr_deltas))
    return Drive(kin, end, stationary_s, stops)


#: make_agile's frequency bands (Hz) and per-band amplitude ranges: velocity (m/s) for the
#: horizontal and vertical position channels, angle (deg) for roll/pitch and yaw.
AGILE_BANDS_HZ = ((0.02, 0.05), (0.07, 0.2), (0.2, 0.5))
AGILE_VEL_H_M_S = ((1.0, 2.0), (0.4, 0.8), (0.15, 0.35))
AGILE_VEL_V_M_S = ((0.3, 0.5), (0.15, 0.3), (0.05, 0.1))
AGILE_TILT_DEG = ((15.0, 25.0), (10.0, 18.0), (6.0, 12.0))    # sum <= 55 deg: pitch < 90
AGILE_YAW_DEG = ((40.0, 90.0), (15.0, 30.0), (5.0, 10.0))


def make_agile(rng: np.random.Generator, driving_s: float = 3600.0,
               stationary_s: float = 740.0, blend_s: float = 5.0) -> Drive:
    """Handheld or drone-like motion (``AgileKinematics``) that excites every rotation and
    accelerometer axis: at rest for ``stationary_s``, then ``driving_s`` seconds of motion
    spans of 100-200 s separated by stops of 10-20 s (C3 ramps of ``blend_s`` in and out),
    ending at rest. Per channel one sinusoid in each band of AGILE_BANDS_HZ (random
    frequency, phase and amplitude): horizontal velocity up to ~3 m/s per axis, vertical up
    to ~0.9 m/s, roll and pitch up to +-55 deg about level, yaw +-(40..90) deg swings on a
    mean rate of one turn per 100-300 s (random sign). Each stop holds the attitude reached
    there (tilted still poses); velocity and Euler rates are C3 in time, acceleration C2.
    Event times are multiples of 0.05 s (the last span ends at ``stationary_s + driving_s``)."""
    q, min_move = 0.05, 30.0

    def snap(x):
        return float(np.round(x / q) * q)

    end = stationary_s + driving_s
    starts, ends, stops = [], [], [(0.0, stationary_s)]
    t = stationary_s
    while end - t >= min_move:
        seg = snap(rng.uniform(100.0, 200.0))
        if t + seg > end - min_move - 10.0:
            seg = end - t                       # the last span ends at rest at the end
        starts.append(t)
        ends.append(t + seg)
        t += seg
        if t >= end:
            break
        stop = snap(rng.uniform(10.0, 20.0))
        if end - (t + stop) < min_move:
            stop = end - t
        stops.append((t, t + stop))
        t += stop
    if not starts:
        stops = [(0.0, end)]
    n_b = len(AGILE_BANDS_HZ)
    omega = 2.0 * np.pi * np.array([[rng.uniform(*b) for b in AGILE_BANDS_HZ]
                                    for _ in range(6)])
    phase = rng.uniform(-np.pi, np.pi, (6, n_b))
    ranges = [AGILE_VEL_H_M_S, AGILE_VEL_H_M_S, AGILE_VEL_V_M_S,
              AGILE_TILT_DEG, AGILE_TILT_DEG, AGILE_YAW_DEG]
    amp = np.array([[rng.uniform(*r) for r in rr] for rr in ranges])
    amp[:3] /= omega[:3]                        # velocity amplitude -> position amplitude
    amp[3:] = np.deg2rad(amp[3:])
    drift = rng.choice([-1.0, 1.0]) * 2.0 * np.pi / rng.uniform(100.0, 300.0)
    euler0 = np.array([0.0, 0.0, rng.uniform(-np.pi, np.pi)])
    kin = AgileKinematics(np.array(starts), np.array(ends), blend_s, amp, omega, phase,
                          euler0, drift)
    return Drive(kin, end, stationary_s, stops)
