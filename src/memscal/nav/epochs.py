"""Observation epochs (the smoother's keyframes, the filter's update epochs) on reference
instants, and reference outages.

Both estimators form their observations at the same kind of instants: every ``step_s`` from
a start on a reference sample, each epoch on the reference sample nearest its target time
where one lies within half the reference's spacing (so the reference enters as it is, never
interpolated), else at the target time inside an outage, where the epoch has no reference
observation. An outage is a reference step longer than OUTAGE_FACTOR times its median
spacing: no factor or update bridges it.

Public names: OUTAGE_FACTOR, Epochs, select_epochs, outages.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from memscal.errors import MemscalError

#: A reference step longer than this many times its median spacing is an outage.
OUTAGE_FACTOR = 2.5


@dataclass
class Epochs:
    """Epoch k at ``time_s[k]`` (s, the reference clock); interval k runs from epoch k to
    k+1. ``on_reference[k]``: a reference sample sits at that instant, so the observations
    of epoch k use it exactly; False inside a reference outage (the IMUs carry it)."""

    time_s: np.ndarray
    on_reference: np.ndarray

    @property
    def size(self) -> int:
        return self.time_s.size


def select_epochs(ref_time_s: np.ndarray, ref_spacing_s: float, t0: float, t_end: float,
                  step_s: float, previous: Epochs | None = None) -> Epochs:
    """Epochs every ``step_s`` from ``t0`` up to ``t_end``, each on the reference sample
    nearest its target time where one lies within half the reference's spacing, else at the
    target (an outage). With ``previous`` (epochs chosen from a shorter stream), those are
    kept and only later ones added."""
    if previous is None and t_end - t0 < step_s:
        raise MemscalError(f"MEMS and reference overlap for only {t_end - t0:.2f} s; at "
                           f"least one interval of {step_s} s is needed")
    first = 0 if previous is None else round((previous.time_s[-1] - t0) / step_s) + 1
    last = int(np.floor((t_end - t0) / step_s + 1e-9))
    targets = t0 + np.arange(first, last + 1) * step_s
    j = np.clip(np.searchsorted(ref_time_s, targets), 1, ref_time_s.size - 1)
    j = np.where(np.abs(ref_time_s[j - 1] - targets) <= np.abs(ref_time_s[j] - targets),
                 j - 1, j)
    on_ref = np.abs(ref_time_s[j] - targets) <= 0.5 * ref_spacing_s + 1e-9
    times = np.where(on_ref, ref_time_s[j], targets)
    ok = times <= t_end + 1e-9
    if previous is not None:
        ok &= times > previous.time_s[-1] + 0.25 * step_s
        times = np.concatenate([previous.time_s, times[ok]])
        on_ref = np.concatenate([previous.on_reference, on_ref[ok]])
    else:
        times, on_ref = times[ok], on_ref[ok]
    return Epochs(times, on_ref)


def outages(time_s: np.ndarray, spacing_s: float, factor: float = OUTAGE_FACTOR
            ) -> list[tuple[float, float]]:
    """(last sample before, first sample after) of every step longer than ``factor`` times
    the stream's spacing, s."""
    d = np.diff(time_s)
    k = np.flatnonzero(d > factor * spacing_s)
    return [(float(time_s[i]), float(time_s[i + 1])) for i in k]
