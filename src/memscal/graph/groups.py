"""Parameter groups of the calibration: which elements of C a calibration estimates and which
it holds at the prior (``calibrate --estimate GROUPS``), and the bias/matrix pairs that a
drive cannot tell apart.

Groups (elements of C, memscal.graph.factors.C_NAMES):
- ``bias``: gyro and accelerometer biases;
- ``scale``: the diagonal of the gyro and accelerometer matrices;
- ``misalignment``: their off-diagonal elements (non-orthogonality and the mounting's small
  angles: a mounting rotation is the antisymmetric part, see docs/coefficients.md);
- ``drift``: the Gauss-Markov drift (held: its sigma becomes 1e-3 of the model's);
- ``time-offset``: the MEMS-to-reference time offset beyond the declared one;
- ``mounting``: the rotation MEMS case -> reference body, any angle (memscal.mounting: a
  coarse stage from the motion, then a small rotation shared by both matrices, the
  variable M_KEY; the result's matrices exclude it). Not estimated by default: the log's
  declared mounting is used and the matrices hold its small errors. With ``mounting`` but
  not ``misalignment`` (a transfer alignment's bias + mounting model) the off-diagonals
  move only together, as that rotation;
- ``lever-arm``: the MEMS sensor's position relative to the reference point, in outer rounds
  (memscal.graph.smoother: the velocity-change fit of memscal.diagnose moves the arm and the
  log is solved again). Not estimated by default (the declared arm is used).

A held element keeps its prior mean with a sigma of HELD_FRACTION of its prior sigma, and
the report lists it as held. Auto-holding (``auto_hold``) holds the matrix element of every
bias/matrix pair whose posterior correlation exceeds CORRELATION_LIMIT: on a car drive the
accelerometer bias against the matrix column of gravity (z), which a bias + mounting model
(a transfer alignment) never estimates; the biases then carry that column's share.

Public names: GROUPS, DEFAULT_GROUPS, HELD_FRACTION, CORRELATION_LIMIT,
held_elements,
parse_groups, correlated_pairs.
"""

from __future__ import annotations

import numpy as np

from memscal.errors import MemscalError
from memscal.graph import factors as fx

GROUPS = ("bias", "scale", "misalignment", "drift", "time-offset", "mounting", "lever-arm")
#: Groups of the default calibration (no --estimate): the log declares the mounting and the
#: lever arm.
DEFAULT_GROUPS = ("bias", "scale", "misalignment", "drift", "time-offset")
#: A held element's prior sigma, as a fraction of the configured one.
HELD_FRACTION = 1e-6
#: |correlation| of a bias with a matrix element above which the pair is reported (and,
#: with auto_hold, the matrix element held).
CORRELATION_LIMIT = 0.95


def parse_groups(text: str) -> tuple[str, ...]:
    """'bias,misalignment' -> ('bias', 'misalignment'); 'all' -> GROUPS; unknown names
    refused."""
    names = tuple(x.strip().lower() for x in text.split(",") if x.strip())
    if "all" in names:
        names = tuple(dict.fromkeys([*GROUPS, *(n for n in names if n != "all")]))
    for n in names:
        if n not in GROUPS:
            raise MemscalError(f"--estimate: unknown group {n!r} (groups: {', '.join(GROUPS)})")
    if not names:
        raise MemscalError("--estimate: no group given")
    return names


def _elements(group: str) -> list[int]:
    diag = [i * 3 + i for i in range(3)]
    off = [i * 3 + j for i in range(3) for j in range(3) if i != j]
    if group == "bias":
        return [*range(fx.SL_BG.start, fx.SL_BG.stop), *range(fx.SL_BA.start, fx.SL_BA.stop)]
    if group == "scale":
        return [fx.SL_KG.start + d for d in diag] + [fx.SL_KA.start + d for d in diag]
    if group == "misalignment":
        return [fx.SL_KG.start + o for o in off] + [fx.SL_KA.start + o for o in off]
    if group == "time-offset":
        return [fx.SL_TAU.start]
    return []


def held_elements(estimate: tuple[str, ...] | None) -> tuple[list[int], bool]:
    """(indices of C held, whether the drift is held) for the groups estimated."""
    if estimate is None:
        return [], False
    held = [i for g in GROUPS if g not in estimate for i in _elements(g)]
    return sorted(held), "drift" not in estimate


def correlated_pairs(cov: np.ndarray, limit: float = CORRELATION_LIMIT) -> list[dict]:
    """Bias/matrix pairs of C's covariance (24 x 24) with |correlation| above limit."""
    s = np.sqrt(np.maximum(np.diag(cov), 1e-300))
    corr = cov / np.outer(s, s)
    out = []
    for b in [*range(fx.SL_BG.start, fx.SL_BG.stop), *range(fx.SL_BA.start, fx.SL_BA.stop)]:
        mats = range(fx.SL_KG.start, fx.SL_KG.stop) if b < fx.SL_BA.start else \
            range(fx.SL_KA.start, fx.SL_KA.stop)
        for k in mats:
            if abs(corr[b, k]) > limit:
                out.append({"bias": fx.C_NAMES[b], "matrix": fx.C_NAMES[k],
                            "correlation": float(corr[b, k]), "matrix_index": int(k)})
    return out
