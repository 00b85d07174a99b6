"""Stamps on the reference clock (memscal.io.timing): regularization against the sample
counter, or against counted periods, checked against the true sample instants."""

import numpy as np
import pytest

from memscal.io.records import ImuSamples
from memscal.io.timing import SampleClock, on_clock


def _stream(duration_s=120.0, rate=200.0, ppm=35.0, drift_ppm=0.0, jitter=0.0, seed=1,
            counter=True, start=3.0):
    """True instants of an oscillator at ``rate`` (1 + ppm) whose rate drifts by drift_ppm
    over the stream, stamps with white jitter, and the counter."""
    rng = np.random.default_rng(seed)
    n = int(duration_s * rate)
    i = np.arange(n, dtype=float)
    frac = i / n
    period = 1.0 / (rate * (1.0 + 1e-6 * (ppm + drift_ppm * frac)))
    true_t = start + np.cumsum(period)
    stamps = true_t + jitter * rng.standard_normal(n)
    inc = rng.standard_normal((n, 3)) * 1e-3
    cnt = (np.arange(n) + 4_294_967_000) % (1 << 32) if counter else None   # wraps
    return true_t, ImuSamples(stamps, inc, inc, None, cnt)


def test_regular_stamps_pass_unchanged():
    _, rec = _stream(jitter=0.0)
    out, rep = on_clock(rec, 200.0)
    assert np.array_equal(out.time_s, rec.time_s)
    assert not rep.regularized and "regular" in rep.note


@pytest.mark.parametrize("counter, jitter", [(True, 0.7e-3), (False, 0.2e-3)])
def test_jittered_stamps_come_back_to_the_sample_instants(counter, jitter):
    """0.7 ms of stamp jitter at 200 Hz with a counter (0.2 ms without one, where samples
    are numbered by counting periods) is removed to ~1/60 of itself: the medians of 1 s
    blocks carry sigma / sqrt(200) each, the 21 s regression averages them further. The
    oscillator is 35 ppm fast and drifts by 5 ppm over the two minutes."""
    true_t, rec = _stream(jitter=jitter, drift_ppm=5.0, counter=counter)
    out, rep = on_clock(rec, 200.0)
    err = out.time_s - true_t
    assert rep.regularized and rep.numbered_by == ("counter" if counter else "stamps")
    assert rep.jitter_rms_s == pytest.approx(jitter, rel=0.1)
    assert np.sqrt(np.mean(err**2)) < jitter / 40.0
    assert np.abs(err).max() < jitter / 8.0


def test_too_much_jitter_without_a_counter_is_said_and_left_alone():
    _, rec = _stream(jitter=0.7e-3, counter=False)
    out, rep = on_clock(rec, 200.0)
    assert not rep.regularized and "no sample counter" in rep.note
    assert np.array_equal(out.time_s, rec.time_s)


def test_streaming_in_pieces_gives_the_whole_record_result():
    true_t, rec = _stream(jitter=0.5e-3, duration_s=90.0)
    whole, _ = on_clock(rec, 200.0, offset_s=0.02)
    clock = SampleClock(200.0, offset_s=0.02)
    rng = np.random.default_rng(5)
    parts, a = [], 0
    while a < len(rec):
        b = min(len(rec), a + int(rng.integers(1, 3000)))
        parts.append(clock.push(rec.slice(a, b)))
        a = b
    parts.append(clock.flush())
    t = np.concatenate([p.time_s for p in parts if p is not None])
    assert t.size == len(rec)
    assert np.abs(t - whole.time_s).max() < 1e-9
    assert np.abs(np.mean(t - true_t) - 0.02) < 2e-5     # the offset is added


def test_dropped_samples_and_delayed_stamps():
    """Dropped samples (counter steps of 2..6) keep their place in time; 1 % of stamps
    delayed by 20 ms (a USB burst) do not pull the fit."""
    true_t, rec = _stream(jitter=0.3e-3, duration_s=100.0)
    rng = np.random.default_rng(2)
    keep = np.ones(len(rec), bool)
    keep[rng.choice(len(rec), 300, replace=False)] = False
    t = rec.time_s.copy()
    late = rng.choice(len(rec), len(rec) // 100, replace=False)
    t[late] += 0.02
    rec2 = ImuSamples(t[keep], rec.dtheta_rad[keep], rec.dvel_m_s[keep], None,
                      rec.counter[keep])
    out, rep = on_clock(rec2, 200.0)
    assert rep.dropped_samples == 300
    err = out.time_s - true_t[keep]
    assert np.abs(err).max() < 3e-5


def test_a_counter_reset_starts_a_new_clock():
    true_t, rec = _stream(jitter=0.4e-3, duration_s=80.0)
    c = rec.counter.copy()
    c[8000:] = np.arange(len(rec) - 8000)       # the unit restarted
    out, rep = on_clock(ImuSamples(rec.time_s, rec.dtheta_rad, rec.dvel_m_s, None, c), 200.0)
    assert rep.counter_resets == 1
    assert np.sqrt(np.mean((out.time_s - true_t) ** 2)) < 2e-5
