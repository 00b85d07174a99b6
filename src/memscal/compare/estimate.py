"""Estimates of the 24 coefficients and the comparison document's vocabulary: the
coefficient groups with their display units, the estimate table's columns, the CSV/MCAP
field names, Estimate and EstimateHistory, and conversions from and to coefficient files.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from memscal.coefficients import (
    CoefficientSet,
    SensorCoefficients,
)
from memscal.errors import MemscalError
from memscal.units import DEG_H, MG

SCHEMA_NAME = "memscal.compare"
SCHEMA_VERSION = 1

_AX = "xyz"



@dataclass(frozen=True)
class _Group:
    name: str
    title: str
    index: slice
    unit: str            # SI unit of the document
    display_unit: str    # unit of the printed table and the report
    display_scale: float  # SI value / display_scale = display value


#: The four coefficient groups.
GROUPS: tuple[_Group, ...] = (
    _Group("gyro_bias", "gyro bias", slice(0, 3), "rad/s", "deg/h", DEG_H),
    _Group("accel_bias", "accel bias", slice(3, 6), "m/s^2", "mg", MG),
    _Group("gyro_matrix", "Kg (gyro scale / misalignment)", slice(6, 15), "1", "ppm", 1e-6),
    _Group("accel_matrix", "Ka (accel scale / misalignment)", slice(15, 24), "1", "ppm", 1e-6),
)


def group_of(index: int) -> _Group:
    for g in GROUPS:
        if g.index.start <= index < g.index.stop:
            return g
    raise IndexError(index)


#: Topic of the user's estimates in an MCAP file (message encoding json).
ONBOARD_TOPIC = "/onboard/estimates"

#: CSV / MCAP-JSON field of each coefficient (same order as COEFFICIENT_NAMES). The 1-sigma
#: of a field is the field name with ``_sigma`` appended.
ESTIMATE_COLUMNS: tuple[str, ...] = tuple(
    [f"gyro_bias_{a}_rad_s" for a in _AX] + [f"accel_bias_{a}_m_s2" for a in _AX]
    + [f"kg_{a}{b}" for a in _AX for b in _AX] + [f"ka_{a}{b}" for a in _AX for b in _AX])
REQUIRED_COLUMNS = ESTIMATE_COLUMNS[:6]

#: JSON schema of one message on ONBOARD_TOPIC.
ESTIMATES_JSON_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "memscal onboard calibration estimate (one epoch)",
    "type": "object",
    "properties": {"time_s": {"type": "number"},
                   **{c: {"type": "number"} for c in ESTIMATE_COLUMNS},
                   **{f"{c}_sigma": {"type": "number", "minimum": 0}
                      for c in ESTIMATE_COLUMNS}},
    "required": ["time_s", *REQUIRED_COLUMNS],
    "additionalProperties": False,
}

#: Pairs of estimates whose difference is reported: (first, second) -> first - second.
PAIRS = (("smoother", "filter"), ("user", "smoother"), ("user", "filter"))


class EstimatesError(MemscalError):
    """A user estimates file (--ekf-estimates) that cannot be read; names file and line."""


# ------------------------------------------------------------------------------ estimates
@dataclass
class EstimateHistory:
    """Estimates over time: time_s (M,) s; value, sigma (M, 24) SI, NaN where not given."""

    time_s: np.ndarray
    value: np.ndarray
    sigma: np.ndarray

    def downsampled(self, max_points: int) -> EstimateHistory:
        m = self.time_s.size
        if m <= max_points:
            return self
        idx = np.unique(np.append(np.linspace(0, m - 1, max_points).round().astype(int),
                                  m - 1))
        return EstimateHistory(self.time_s[idx], self.value[idx], self.sigma[idx])

    def to_json(self) -> dict[str, Any]:
        return {"time_s": self.time_s, "value": self.value, "sigma": self.sigma}


@dataclass
class Estimate:
    """One coefficient estimate: value and sigma (24,) SI in COEFFICIENT_NAMES order, NaN
    where the producer did not give it; optional full covariance (24, 24), same order."""

    label: str
    value: np.ndarray
    sigma: np.ndarray
    covariance: np.ndarray | None = None
    history: EstimateHistory | None = None
    source: dict[str, Any] = field(default_factory=dict)

    @property
    def provided(self) -> np.ndarray:
        return np.isfinite(self.value)


def coefficient_vector(c: CoefficientSet) -> np.ndarray:
    """(24,) [bg, ba, vec Kg, vec Ka] (row-major) of a coefficient set, SI."""
    return np.concatenate([c.gyro.bias, c.accel.bias, c.gyro.matrix.ravel(),
                           c.accel.matrix.ravel()]).astype(float)


def sigma_vector(c: CoefficientSet) -> np.ndarray:
    """(24,) 1-sigma of a coefficient set in the same order; NaN where the file has none."""
    nan3, nan9 = np.full(3, np.nan), np.full(9, np.nan)

    def part(x, empty):
        return empty if x is None else np.asarray(x, float).ravel()

    return np.concatenate([part(c.gyro.bias_sigma, nan3), part(c.accel.bias_sigma, nan3),
                           part(c.gyro.matrix_sigma, nan9), part(c.accel.matrix_sigma, nan9)])


def estimate_from_coefficients(c: CoefficientSet, label: str,
                               covariance: np.ndarray | None = None,
                               source: dict | None = None) -> Estimate:
    """An Estimate from a coefficients document (sigmas NaN where it gives none)."""
    return Estimate(label, coefficient_vector(c), sigma_vector(c), covariance,
                    source=dict(source or {"kind": c.source_kind, "detail": c.source_detail}))


def estimate_to_coefficients(est: Estimate) -> CoefficientSet:
    """A CoefficientSet of an estimate, coefficients not given taken as zero (for the
    free-inertial proof)."""
    v = np.where(np.isfinite(est.value), est.value, 0.0)
    return CoefficientSet(
        gyro=SensorCoefficients(bias=v[0:3], matrix=v[6:15].reshape(3, 3)),
        accel=SensorCoefficients(bias=v[3:6], matrix=v[15:24].reshape(3, 3)),
        source_kind="user", source_detail=f"{est.label} estimate (coefficients not given: 0)")
