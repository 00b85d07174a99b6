"""Side-by-side comparison of the two estimators on one log: the factor-graph smoother
(memscal.graph, the product's estimator) and the paper's error-state Kalman filter
(memscal.ekf, the baseline), optionally against a known truth (simulation) and against the
estimates of a user's own on-board filter. See docs/compare.md.

What is compared, per coefficient (all 24 of docs/coefficients.md, in the order of
``COEFFICIENT_NAMES``: gyro.bias[i], accel.bias[i], gyro.matrix[i][j], accel.matrix[i][j]):
each estimate with its 1-sigma, the difference of two estimates in combined sigmas
``(a - b) / sqrt(sa^2 + sb^2)`` (``difference_in_sigmas``) and, with a truth, each estimate's
error ``estimate - truth`` in units and in its own sigmas. Per group (gyro bias, accel bias,
Kg, Ka) RMS summaries, NEES and the smoother/filter ratio of the RMS errors. Then the
free-inertial proof (memscal.nav.free_inertial): dS over the driving part with each
coefficient set applied, and the run times of both estimators.

Units: SI everywhere in the document (rad/s, m/s^2, dimensionless K, m, s); the printed
table and the HTML report show deg/h, mg and ppm (``GROUPS`` holds the display scales).

Public names:
    COEFFICIENT_NAMES, GROUPS, ONBOARD_TOPIC, ESTIMATE_COLUMNS, ESTIMATES_JSON_SCHEMA,
    SCHEMA_NAME, SCHEMA_VERSION, EstimatesError, Estimate, EstimateHistory, Comparison,
    coefficient_vector, sigma_vector, difference_in_sigmas, estimate_from_coefficients,
    estimate_to_coefficients, compare_estimates, read_user_estimates, read_estimates_csv,
    read_estimates_mcap, write_estimates_mcap, run_comparison, save_document, document_text,
    to_json_types, format_table, display_name, group_of.
"""

from __future__ import annotations

import csv
import json
import math
import os
import re
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from memscal import __version__
from memscal.coefficients import (
    COEFFICIENT_NAMES,
    CoefficientSet,
    SensorCoefficients,
    load_coefficients,
)
from memscal.ekf import model as M
from memscal.errors import MemscalError
from memscal.jsonfile import read_text, to_json_types, write_text_atomic
from memscal.quality import summary_lines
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
_REQUIRED_COLUMNS = ESTIMATE_COLUMNS[:6]

#: JSON schema of one message on ONBOARD_TOPIC.
ESTIMATES_JSON_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "memscal onboard calibration estimate (one epoch)",
    "type": "object",
    "properties": {"time_s": {"type": "number"},
                   **{c: {"type": "number"} for c in ESTIMATE_COLUMNS},
                   **{f"{c}_sigma": {"type": "number", "minimum": 0}
                      for c in ESTIMATE_COLUMNS}},
    "required": ["time_s", *_REQUIRED_COLUMNS],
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


def difference_in_sigmas(a, sigma_a, b, sigma_b) -> np.ndarray:
    """``(a - b) / sqrt(sigma_a^2 + sigma_b^2)``, element-wise. A missing (NaN) sigma counts
    as 0; NaN where a value is missing or both sigmas are 0/missing."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    sa = np.nan_to_num(np.asarray(sigma_a, float), nan=0.0)
    sb = np.nan_to_num(np.asarray(sigma_b, float), nan=0.0)
    den = np.sqrt(sa * sa + sb * sb)
    with np.errstate(divide="ignore", invalid="ignore"):
        out = (a - b) / den
    return np.where(den > 0, out, np.nan)


def _own_sigmas(err: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    with np.errstate(divide="ignore", invalid="ignore"):
        z = err / sigma
    return np.where(np.isfinite(sigma) & (sigma > 0), z, np.nan)


def _rms(x: np.ndarray) -> float:
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    return float(np.sqrt(np.mean(x * x))) if x.size else math.nan


def _max_abs(x: np.ndarray) -> float:
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    return float(np.max(np.abs(x))) if x.size else math.nan


def _nees(err: np.ndarray, est: Estimate, sl: slice) -> tuple[float, str, int]:
    """(NEES, what it used: "covariance" | "sigmas" | "none", degrees of freedom)."""
    e = err[sl]
    ok = np.isfinite(e)
    if not ok.any():
        return math.nan, "none", 0
    if est.covariance is not None and ok.all():
        cov = est.covariance[sl, sl]
        try:
            return float(e @ np.linalg.solve(cov, e)), "covariance", int(e.size)
        except np.linalg.LinAlgError:
            pass
    z = _own_sigmas(e, est.sigma[sl])
    z = z[np.isfinite(z)]
    return (float(z @ z), "sigmas", int(z.size)) if z.size else (math.nan, "none", 0)


def compare_estimates(estimates: dict[str, Estimate],
                      truth: CoefficientSet | None = None) -> dict[str, Any]:
    """Per-coefficient rows, per-group and overall summaries of the estimates (keys
    'filter', 'smoother' and optionally 'user') against each other and the truth.

    Returns {"coefficients": [row x 24], "groups": {group: summary}, "overall": {...}}; see
    docs/compare.md for every field. Values SI; NaN where not available.
    """
    tv = None if truth is None else coefficient_vector(truth)
    labels = [k for k in ("filter", "smoother", "user") if k in estimates]
    pairs = [(a, b) for a, b in PAIRS if a in estimates and b in estimates]
    diffs = {f"{a}_minus_{b}": (estimates[a].value - estimates[b].value,
                                difference_in_sigmas(estimates[a].value, estimates[a].sigma,
                                                     estimates[b].value, estimates[b].sigma))
             for a, b in pairs}
    errors = {}
    if tv is not None:
        for k in labels:
            err = estimates[k].value - tv
            errors[k] = (err, _own_sigmas(err, estimates[k].sigma))

    rows = []
    for i, name in enumerate(COEFFICIENT_NAMES):
        g = group_of(i)
        row: dict[str, Any] = {"name": name, "group": g.name, "unit": g.unit}
        for k in labels:
            row[k] = {"value": estimates[k].value[i], "sigma": estimates[k].sigma[i]}
        row["differences"] = {key: {"value": d[i], "in_sigmas": z[i]}
                              for key, (d, z) in diffs.items()}
        row["truth"] = None if tv is None else tv[i]
        if tv is not None:
            row["errors"] = {k: {"value": e[i], "in_own_sigmas": z[i]}
                             for k, (e, z) in errors.items()}
        rows.append(row)

    groups: dict[str, Any] = {}
    for g in GROUPS:
        sl = g.index
        summ: dict[str, Any] = {"title": g.title, "unit": g.unit, "count": sl.stop - sl.start,
                                "estimates": {}, "differences": {}}
        for k in labels:
            est = estimates[k]
            d: dict[str, Any] = {"provided": int(est.provided[sl].sum()),
                                 "rms_sigma": _rms(est.sigma[sl])}
            if tv is not None:
                err, z = errors[k]
                nees, nees_from, dof = _nees(err, est, sl)
                d.update({"rms_error": _rms(err[sl]), "max_abs_error": _max_abs(err[sl]),
                          "rms_error_in_own_sigmas": _rms(z[sl]),
                          "max_abs_error_in_own_sigmas": _max_abs(z[sl]),
                          "within_3_sigma": int(np.sum(np.abs(z[sl]) <= 3.0)),
                          "nees": nees, "nees_from": nees_from, "nees_dof": dof})
            summ["estimates"][k] = d
        for key, (dv, z) in diffs.items():
            summ["differences"][key] = {"rms_in_sigmas": _rms(z[sl]),
                                        "max_abs_in_sigmas": _max_abs(z[sl]),
                                        "rms_value": _rms(dv[sl])}
        if "filter" in estimates and "smoother" in estimates:
            f, s = summ["estimates"]["filter"], summ["estimates"]["smoother"]
            ratio = {"rms_sigma": _ratio(s["rms_sigma"], f["rms_sigma"])}
            if tv is not None:
                ratio["rms_error"] = _ratio(s["rms_error"], f["rms_error"])
            summ["smoother_over_filter"] = ratio
        groups[g.name] = summ

    overall: dict[str, Any] = {"estimates": {}}
    for k in labels:
        est = estimates[k]
        d = {"provided": int(est.provided.sum())}
        if tv is not None:
            err, z = errors[k]
            nees, nees_from, dof = _nees(err, est, slice(0, 24))
            d.update({"rms_error_in_own_sigmas": _rms(z), "max_abs_error_in_own_sigmas":
                      _max_abs(z), "within_3_sigma": int(np.sum(np.abs(z) <= 3.0)),
                      "nees": nees, "nees_from": nees_from, "nees_dof": dof})
        overall["estimates"][k] = d
    overall["differences"] = {key: {"rms_in_sigmas": _rms(z), "max_abs_in_sigmas": _max_abs(z)}
                              for key, (_, z) in diffs.items()}
    return {"coefficients": rows, "groups": groups, "overall": overall}


def _ratio(a: float, b: float) -> float:
    return a / b if (math.isfinite(a) and math.isfinite(b) and b > 0) else math.nan


# ------------------------------------------------------------------------- user estimates
_SIGMA_SUFFIX = "_sigma"
_COLUMN_INDEX = {c: i for i, c in enumerate(ESTIMATE_COLUMNS)}


def _field_index(name: str) -> tuple[int, bool] | None:
    """(coefficient index, is_sigma) of a CSV column / JSON field, None if unknown."""
    if name in _COLUMN_INDEX:
        return _COLUMN_INDEX[name], False
    if name.endswith(_SIGMA_SUFFIX) and name[:-len(_SIGMA_SUFFIX)] in _COLUMN_INDEX:
        return _COLUMN_INDEX[name[:-len(_SIGMA_SUFFIX)]], True
    return None


def _check_fields(names: list[str], where: str) -> list[tuple[int, bool] | None]:
    """Map field names to (index, is_sigma); None for time_s. Raises EstimatesError."""
    seen = set()
    out: list[tuple[int, bool] | None] = []
    for name in names:
        if name in seen:
            raise EstimatesError(f"{where}: field '{name}' appears twice")
        seen.add(name)
        if name == "time_s":
            out.append(None)
            continue
        idx = _field_index(name)
        if idx is None:
            raise EstimatesError(
                f"{where}: unknown field '{name}'; known: time_s, "
                f"{', '.join(ESTIMATE_COLUMNS)} and each with '_sigma' appended "
                "(SI units, see docs/compare.md)")
        out.append(idx)
    missing = [c for c in ("time_s", *_REQUIRED_COLUMNS) if c not in seen]
    if missing:
        raise EstimatesError(f"{where}: required field(s) missing: {', '.join(missing)}")
    for name in names:
        if name.endswith(_SIGMA_SUFFIX) and name[:-len(_SIGMA_SUFFIX)] not in seen:
            raise EstimatesError(f"{where}: field '{name}' given without its value field "
                                 f"'{name[:-len(_SIGMA_SUFFIX)]}'")
    return out


def _estimate_from_table(times: list[float], table: np.ndarray,
                         fields: list[tuple[int, bool] | None], fmt: str,
                         path: Path, extra: dict) -> Estimate:
    m = len(times)
    value = np.full((m, 24), np.nan)
    sigma = np.full((m, 24), np.nan)
    for col, f in enumerate(fields):
        if f is None:
            continue
        (sigma if f[1] else value)[:, f[0]] = table[:, col]
    hist = EstimateHistory(np.asarray(times, float), value, sigma)
    src = {"kind": "user", "file": str(path), "format": fmt, "epochs": m,
           "first_time_s": float(times[0]), "last_time_s": float(times[-1]),
           "fields": [n for n in ESTIMATE_COLUMNS if np.isfinite(value[-1, _COLUMN_INDEX[n]])],
           "final": "last epoch", **extra}
    return Estimate("user", value[-1].copy(), sigma[-1].copy(), None, hist, src)


def _number(text: str, where: str) -> float:
    try:
        x = float(text)
    except ValueError:
        raise EstimatesError(f"{where}: {text.strip()!r} is not a number") from None
    if not math.isfinite(x):
        raise EstimatesError(f"{where}: {text.strip()!r} is not a finite number")
    return x


def read_estimates_csv(path: str | os.PathLike) -> Estimate:
    """Read a CSV time series of estimates (docs/compare.md): a header line naming the
    columns, one row per epoch, last row = final estimate. Lines starting with '#' and blank
    lines are skipped. Errors name the file, line and column."""
    path = Path(path)
    text = read_text(path, "estimates file (CSV)", EstimatesError, encoding="utf-8-sig")
    header: list[str] | None = None
    fields: list[tuple[int, bool] | None] = []
    times: list[float] = []
    rows: list[list[float]] = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        cells = next(csv.reader([line]))
        if header is None:
            header = [c.strip() for c in cells]
            fields = _check_fields(header, f"{path}: line {lineno} (header)")
            t_col = header.index("time_s")
            continue
        if len(cells) != len(header):
            raise EstimatesError(f"{path}: line {lineno}: {len(cells)} fields, the header "
                                 f"has {len(header)}")
        vals = [_number(c, f"{path}: line {lineno}, column '{header[k]}'")
                for k, c in enumerate(cells)]
        for k, f in enumerate(fields):
            if f is not None and f[1] and vals[k] < 0:
                raise EstimatesError(f"{path}: line {lineno}, column '{header[k]}': a sigma "
                                     f"must be >= 0, got {vals[k]}")
        t = vals[t_col]
        if times and not t > times[-1]:
            raise EstimatesError(f"{path}: line {lineno}, column 'time_s': {t} does not "
                                 f"increase (previous {times[-1]})")
        times.append(t)
        rows.append(vals)
    if header is None:
        raise EstimatesError(f"{path}: empty file, expected a header line (docs/compare.md)")
    if not rows:
        raise EstimatesError(f"{path}: no data rows after the header")
    return _estimate_from_table(times, np.asarray(rows, float), fields, "csv", path, {})


def write_estimates_mcap(path: str | os.PathLike, time_s, fields: dict[str, Any],
                         topic: str = ONBOARD_TOPIC) -> None:
    """Write estimates as MCAP: one JSON message per epoch on ``topic`` (schema encoding
    jsonschema, ESTIMATES_JSON_SCHEMA). ``fields`` maps field names (ESTIMATE_COLUMNS, with
    or without '_sigma') to arrays of len(time_s). Mainly for tests and as an example."""
    from mcap.writer import Writer

    t = np.asarray(time_s, float)
    cols = {k: np.asarray(v, float).reshape(t.size) for k, v in fields.items()}
    with open(path, "wb") as fh:
        w = Writer(fh)
        w.start(profile="", library=f"memscal {__version__}")
        sid = w.register_schema(name="memscal/OnboardEstimate", encoding="jsonschema",
                                data=json.dumps(ESTIMATES_JSON_SCHEMA).encode())
        cid = w.register_channel(topic=topic, message_encoding="json", schema_id=sid)
        for k in range(t.size):
            msg = {"time_s": float(t[k]), **{n: float(c[k]) for n, c in cols.items()}}
            ns = max(0, round(t[k] * 1e9))
            w.add_message(cid, log_time=ns, publish_time=ns, sequence=k,
                          data=json.dumps(msg).encode())
        w.finish()


def read_estimates_mcap(path: str | os.PathLike, topic: str = ONBOARD_TOPIC) -> Estimate:
    """Read estimates from the JSON channel ``topic`` of an MCAP file (it may be the
    calibration log itself). Every message carries the same fields; the last is final."""
    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    path = Path(path)
    times: list[float] = []
    rows: list[list[float]] = []
    names: list[str] | None = None
    fields: list[tuple[int, bool] | None] = []
    topics: set[str] = set()
    try:
        with open(path, "rb") as fh:
            reader = make_reader(fh)
            for k, (_, channel, message) in enumerate(reader.iter_messages(topics=[topic])):
                where = f"{path}: topic {topic}, message {k + 1} (log time " \
                        f"{message.log_time / 1e9:.3f} s)"
                if channel.message_encoding != "json":
                    raise EstimatesError(f"{path}: topic {topic} has message encoding "
                                         f"{channel.message_encoding!r}, expected 'json'")
                try:
                    msg = json.loads(message.data)
                except (json.JSONDecodeError, UnicodeDecodeError) as exc:
                    raise EstimatesError(f"{where}: not valid JSON ({exc})") from None
                if not isinstance(msg, dict):
                    raise EstimatesError(f"{where}: expected a JSON object")
                if names is None:
                    names = list(msg)
                    fields = _check_fields(names, where)
                elif set(msg) != set(names):
                    diff = sorted(set(msg) ^ set(names))
                    raise EstimatesError(f"{where}: fields differ from the first message's "
                                         f"({', '.join(diff)})")
                vals = []
                for n, f in zip(names, fields, strict=True):
                    x = msg[n]
                    if isinstance(x, bool) or not isinstance(x, int | float) \
                            or not math.isfinite(x):
                        raise EstimatesError(f"{where}, field '{n}': {x!r} is not a finite "
                                             "number")
                    if f is not None and f[1] and x < 0:
                        raise EstimatesError(f"{where}, field '{n}': a sigma must be >= 0")
                    vals.append(float(x))
                t = vals[names.index("time_s")]
                if times and not t > times[-1]:
                    raise EstimatesError(f"{where}, field 'time_s': {t} does not increase")
                times.append(t)
                rows.append(vals)
            if not rows:
                try:
                    summary = reader.get_summary()
                    if summary is not None:
                        topics = {c.topic for c in summary.channels.values()}
                except (McapError, ValueError, OSError):
                    pass
    except OSError as exc:
        raise EstimatesError(f"{path}: cannot read ({exc.strerror})") from None
    except (McapError, ValueError, EOFError) as exc:
        raise EstimatesError(f"{path}: not a readable MCAP file ({exc})") from None
    if not rows:
        raise EstimatesError(f"{path}: no messages on topic {topic}"
                             + (f" (topics: {', '.join(sorted(topics))})" if topics else ""))
    assert names is not None
    return _estimate_from_table(times, np.asarray(rows, float), fields, "mcap", path,
                                {"topic": topic})


def read_user_estimates(path: str | os.PathLike, topic: str = ONBOARD_TOPIC) -> Estimate:
    """The user's own estimates: a coefficients file (JSON, docs/coefficients.md), a CSV
    time series or an MCAP file with a JSON channel (docs/compare.md), told apart by their
    first bytes."""
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            head = fh.read(64)
    except OSError as exc:
        raise EstimatesError(f"{path}: cannot read ({exc.strerror})") from None
    if head.startswith(b"\x89MCAP"):
        return read_estimates_mcap(path, topic)
    if head.lstrip(b"\xef\xbb\xbf \t\r\n").startswith(b"{"):
        c = load_coefficients(path)
        est = estimate_from_coefficients(c, "user", source={
            "kind": c.source_kind, "detail": c.source_detail, "file": str(path),
            "format": "coefficients", "epochs": 1})
        return est
    return read_estimates_csv(path)


# ------------------------------------------------------------------------------- running
@dataclass
class Comparison:
    """What run_comparison produced: the JSON document (``document``), the estimates
    (keys filter, smoother, user), the truth, the free-inertial runs per set and the
    estimators' own results."""

    document: dict[str, Any]
    estimates: dict[str, Estimate]
    truth: CoefficientSet | None
    free_inertial: dict[str, Any]
    smoother_result: Any
    ekf_result: Any


def _ekf_estimate(res) -> Estimate:
    """Filter result -> Estimate in COEFFICIENT_NAMES order (its own covariance order is
    bg, vec Kg, ba, vec Ka; mapped by name)."""
    c = res.coefficients
    perm_a = np.asarray([list(res.calibration_names).index(n) for n in COEFFICIENT_NAMES])
    cov = np.asarray(res.calibration_covariance)[np.ix_(perm_a, perm_a)]
    est = estimate_from_coefficients(c, "filter", cov, {
        "kind": "ekf", "detail": c.source_detail, "module": "memscal.ekf"})
    # history: coefficients after each update, sigmas of the calibration error states
    h = res.history
    names = list(h.state_names)
    cols = [names.index(M.CAL_NAMES[k]) for k in M.TO_COEFFICIENT_ORDER]
    value = np.hstack([h.gyro_bias, h.accel_bias, h.gyro_matrix, h.accel_matrix])
    est.history = EstimateHistory(np.asarray(h.time_s, float), value,
                                  np.asarray(h.sigma)[:, cols])
    return est


def _smoother_estimate(res) -> Estimate:
    est = estimate_from_coefficients(res.coefficients, "smoother", np.asarray(res.covariance),
                                     {"kind": "smoother", "detail":
                                      res.coefficients.source_detail, "module": "memscal.graph"})
    if res.partials:
        est.history = EstimateHistory(
            np.array([p.time_s for p in res.partials], float),
            np.array([np.asarray(p.calibration)[:24] for p in res.partials], float),
            np.array([np.asarray(p.sigma)[:24] for p in res.partials], float))
    return est


def _ds_curve(fi, max_points: int = 1000) -> dict[str, Any]:
    t = fi.time_s - fi.start_s
    n = t.size
    if n > max_points:
        idx = np.unique(np.concatenate([np.linspace(0, n - 1, max_points).round().astype(int),
                                        [int(np.argmax(fi.ds_m)), n - 1]]))
    else:
        idx = np.arange(n)
    return {"time_since_start_s": t[idx], "ds_m": fi.ds_m[idx]}


def run_comparison(log, *, truth: CoefficientSet | None = None,
                   factory: CoefficientSet | None = None, user: Estimate | None = None,
                   smoother_config=None, ekf_config=None,
                   progress: Callable[[str, float], None] | None = None,
                   partial: Callable[[float, Any], None] | None = None,
                   log_path: str = "", inputs: dict[str, Any] | None = None,
                   history_points: int = 400) -> Comparison:
    """Run the smoother and the filter on ``log`` (a CalibrationLog), compare them (and the
    user's estimate, the truth), navigate freely with each coefficient set, and build the
    comparison document (docs/compare.md). ``factory``: prior of both estimators and the
    'factory' free-inertial set (raw data); ``progress(phase, fraction)``;
    ``partial(fraction, estimate)`` receives the smoother's partial estimates
    (memscal.graph.smoother.PartialEstimate) while it streams."""
    from memscal.ekf import EkfConfig, run_ekf
    from memscal.graph import SmootherConfig, calibrate
    from memscal.nav import metrics
    from memscal.nav.free_inertial import free_inertial

    report = progress or (lambda phase, frac: None)
    t_all = time.perf_counter()
    report("smoother", 0.0)
    t0 = time.perf_counter()

    def smoother_progress(phase: str, frac: float, est) -> None:
        report("smoother", 0.6 * frac)
        if est is not None and partial is not None:
            partial(0.6 * frac, est)

    sres = calibrate(log, smoother_config or SmootherConfig(), factory=factory,
                     progress=smoother_progress)
    t_smoother = time.perf_counter() - t0
    report("filter", 0.6)
    t0 = time.perf_counter()
    eres = run_ekf(log, ekf_config or EkfConfig(), factory=factory,
                   progress=lambda phase, frac: report("filter", 0.6 + 0.25 * frac))
    t_filter = time.perf_counter() - t0

    estimates = {"filter": _ekf_estimate(eres), "smoother": _smoother_estimate(sres)}
    if user is not None:
        estimates["user"] = user
    table = compare_estimates(estimates, truth)

    # ---- free-inertial proof
    report("free-inertial", 0.85)
    meta = log.metadata
    applied = meta.factory_coefficients is not None
    sets: list[tuple[str, CoefficientSet | None, str]] = [
        ("as_logged", None, "the logged data as recorded: factory coefficients already "
         "applied by the unit" if applied else "the logged (raw) data, no correction")]
    if factory is not None:
        sets.append(("factory", factory, "the --factory coefficients removed"))
    sets.append(("filter", eres.coefficients, "the filter's (EKF) estimate removed"))
    sets.append(("smoother", sres.coefficients, "the smoother's estimate removed"))
    if truth is not None:
        sets.append(("truth", truth, "the true coefficients removed (systematic part only)"))
    if user is not None:
        sets.append(("user", estimate_to_coefficients(user),
                     "the user's estimate removed (coefficients not given taken as 0)"))
    t0 = time.perf_counter()
    fis: dict[str, Any] = {}
    fi_doc: dict[str, Any] = {}
    for k, (label, coeffs, what) in enumerate(sets):
        fi = free_inertial(log, coeffs)
        fis[label] = fi
        dur = float(fi.time_s[-1] - fi.start_s)
        fi_doc[label] = {
            "description": what, "duration_s": dur, "final_ds_m": fi.final_ds_m,
            "max_ds_m": fi.max_ds_m,
            "time_of_max_s": float(fi.time_s[int(np.argmax(fi.ds_m))] - fi.start_s),
            "equivalent_gyro_drift_rad_s": metrics.equivalent_gyro_drift_rad_s(
                fi.ds_m, fi.time_s - fi.start_s),
            "curve": _ds_curve(fi)}
        report("free-inertial", 0.85 + 0.15 * (k + 1) / len(sets))
    base = fi_doc["as_logged"]["max_ds_m"]
    for d in fi_doc.values():
        d["as_logged_over_this_max_ds"] = _ratio(base, d["max_ds_m"])
    t_fi = time.perf_counter() - t0
    first = next(iter(fis.values()))

    span = float(min(log.mems.time_s[-1], log.reference.time_s[-1])
                 - max(log.mems.time_s[0], log.reference.time_s[0]))
    ek = eres.report["ekf"]
    doc: dict[str, Any] = {
        "schema": SCHEMA_NAME, "schema_version": SCHEMA_VERSION,
        "software": f"memscal {__version__}",
        "created_utc": datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "log": {"path": str(log_path), "unit_serial": meta.unit_serial,
                "imu_model": meta.imu_model, "start_s": float(log.mems.time_s[0]),
                "end_s": float(log.mems.time_s[-1]), "span_s": span,
                "stationary_end_s": meta.stationary_end_s,
                "data": "factory_applied" if applied else "raw",
                "reference_imu": log.reference_imu is not None},
        "inputs": dict(inputs or {}),
        "units": {"gyro_bias": "rad/s", "accel_bias": "m/s^2", "gyro_matrix": "1",
                  "accel_matrix": "1", "time": "s", "ds": "m",
                  "equivalent_gyro_drift": "rad/s",
                  "display": {g.name: {"unit": g.display_unit, "scale": g.display_scale}
                              for g in GROUPS}},
        "coefficient_order": list(COEFFICIENT_NAMES),
        "estimators": {k: {"label": e.label, **e.source} for k, e in estimates.items()},
        **table,
        "free_inertial": {"start_s": first.start_s, "end_s": float(first.time_s[-1]),
                          "vertical": "aided", "sets": fi_doc},
        "run_times_s": {"smoother": t_smoother, "filter": t_filter, "free_inertial": t_fi,
                        "total": time.perf_counter() - t_all},
        "x_realtime": {"smoother": _ratio(span, t_smoother), "filter": _ratio(span, t_filter)},
        "smoother": {"prior_source": sres.report.get("prior_source"),
                     "observability": sres.report.get("observability"),
                     "solver": sres.report.get("solver"),
                     "residuals": sres.report.get("residuals"),
                     "quality": sres.report.get("quality"),
                     "timing": sres.report.get("timing")},
        "filter": {"prior_source": ek.get("prior_source"),
                   "reference_increments": ek.get("reference_increments"),
                   "defaults_used": ek.get("defaults_used"),
                   "update_epochs": ek.get("update_epochs"),
                   "scalar_updates": ek.get("scalar_updates"),
                   "gate_sigma": ek.get("gate_sigma"), "gating": ek.get("gating"),
                   "run_time_s_own": ek.get("run_time_s"),
                   "quality": eres.report.get("quality"),
                   "timing": eres.report.get("timing")},
        "histories": {k: e.history.downsampled(history_points).to_json()
                      for k, e in estimates.items() if e.history is not None},
    }
    report("done", 1.0)
    return Comparison(doc, estimates, truth, fis, sres, eres)


# ------------------------------------------------------------------------------- output
_NUMBER = r"(?:-?[0-9][0-9.eE+\-]*|null)"
#: A list of numbers as json.dumps(indent=...) writes it: "[", newline, one item per line.
#: (JSON strings cannot hold a raw newline, so this never matches inside a string.)
_NUM_LIST = re.compile(r"\[\n\s*(" + _NUMBER + r"(?:,\n\s*" + _NUMBER + r")*)\n\s*\]")


def document_text(doc: dict[str, Any]) -> str:
    """The document as JSON text: indented, lists of numbers on one line."""
    text = json.dumps(to_json_types(doc), indent=2, allow_nan=False)
    return _NUM_LIST.sub(lambda m: "[" + ", ".join(x.strip() for x in m.group(1).split(","))
                         + "]", text)


def save_document(doc: dict[str, Any], path: str | os.PathLike) -> None:
    """Write the comparison document atomically (temporary file + rename)."""
    write_text_atomic(path, document_text(doc) + "\n")


def _fmt(x, scale: float = 1.0, spec: str = "+.4f") -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    return format(x / scale, spec)


def display_name(name: str) -> str:
    """'gyro.matrix[0][2]' -> 'Kg[0][2]' etc. (short names of the table)."""
    return (name.replace("gyro.matrix", "Kg").replace("accel.matrix", "Ka")
            .replace("gyro.bias", "bg").replace("accel.bias", "ba"))


def format_table(doc: dict[str, Any]) -> str:
    """A readable text report of a comparison document (display units deg/h, mg, ppm)."""
    doc = to_json_types(doc)
    labels = [k for k in ("filter", "smoother", "user") if k in doc["estimators"]]
    has_truth = any(r.get("truth") is not None for r in doc["coefficients"])
    out = []
    lg = doc["log"]
    out.append(f"comparison of {lg['path'] or 'the log'}: unit {lg['unit_serial']} "
               f"({lg['imu_model']}), {lg['span_s']:.0f} s, data {lg['data']}")
    out.append("values ± 1 sigma; Δ/σ = (smoother − filter) / sqrt(σf² + σs²)"
               + ("; u−s/σ = the same for user − smoother" if "user" in labels else "")
               + ("; err/σ = (estimate − truth) / own sigma" if has_truth else ""))
    hdr = f"{'coefficient':<11} {'unit':<5} " + " ".join(f"{k + ' ± σ':>22}" for k in labels)
    hdr += f" {'Δ/σ':>7}"
    if "user" in labels:
        hdr += f" {'u−s/σ':>7}"
    if has_truth:
        hdr += f" {'truth':>10} " + " ".join(f"{'err/σ ' + k[:4]:>10}" for k in labels)
    out.append(hdr)
    for r in doc["coefficients"]:
        g = next(g for g in GROUPS if g.name == r["group"])
        sc = g.display_scale
        spec = "+.4f" if g.name.endswith("bias") else "+.1f"
        line = f"{display_name(r['name']):<11} {g.display_unit:<5} "
        line += " ".join(f"{_fmt(r[k]['value'], sc, spec):>11} ± "
                         f"{_fmt(r[k]['sigma'], sc, spec[1:]):<8}" for k in labels)
        d = r["differences"].get("smoother_minus_filter", {}).get("in_sigmas")
        line += f" {_fmt(d, 1.0, '+.2f'):>7}"
        if "user" in labels:
            line += f" {_fmt(r['differences']['user_minus_smoother']['in_sigmas'], 1, '+.2f'):>7}"
        if has_truth:
            line += f" {_fmt(r['truth'], sc, spec):>10} " + " ".join(
                f"{_fmt(r['errors'][k]['in_own_sigmas'], 1, '+.2f'):>10}" for k in labels)
        out.append(line)
    out.append("")
    out.append("per group" + (" (RMS error in display units / RMS error in own sigmas)"
                              if has_truth else " (RMS sigma in display units)"))
    for g in GROUPS:
        s = doc["groups"][g.name]
        parts = []
        for k in labels:
            e = s["estimates"][k]
            if has_truth:
                parts.append(f"{k} {_fmt(e['rms_error'], g.display_scale, '.4g')} / "
                             f"{_fmt(e['rms_error_in_own_sigmas'], 1, '.2f')}σ")
            else:
                parts.append(f"{k} σ {_fmt(e['rms_sigma'], g.display_scale, '.4g')}")
        d = s["differences"].get("smoother_minus_filter", {})
        extra = f"; smoother−filter RMS {_fmt(d.get('rms_in_sigmas'), 1, '.2f')}σ"
        ratio = s.get("smoother_over_filter", {})
        if has_truth and ratio:
            extra += f"; smoother/filter RMS error {_fmt(ratio.get('rms_error'), 1, '.3f')}"
        out.append(f"  {g.title:<32} [{g.display_unit}] " + ", ".join(parts) + extra)
    out.append("")
    fi = doc["free_inertial"]
    out.append(f"free-inertial dS from t = {fi['start_s']:.1f} s (end of the stationary part) "
               f"to {fi['end_s']:.1f} s")
    out.append(f"  {'set':<10} {'final dS, km':>13} {'max dS, km':>11} "
               f"{'equiv. drift, deg/h':>20} {'as logged / this':>17}")
    for k, d in fi["sets"].items():
        drift = d["equivalent_gyro_drift_rad_s"]
        out.append(f"  {k:<10} {_fmt(d['final_ds_m'], 1e3, '.3f'):>13} "
                   f"{_fmt(d['max_ds_m'], 1e3, '.3f'):>11} {_fmt(drift, DEG_H, '.4f'):>20} "
                   f"{_fmt(d['as_logged_over_this_max_ds'], 1, '.1f'):>17}")
    rt = doc["run_times_s"]
    out.append("")
    out.append(f"run times: smoother {rt['smoother']:.2f} s, filter {rt['filter']:.2f} s, "
               f"free-inertial {rt['free_inertial']:.2f} s, total {rt['total']:.2f} s")
    weak = (doc.get("smoother", {}).get("observability") or {}).get("poorly_determined")
    if weak:
        out.append(f"smoother: poorly determined (posterior/prior sigma > 0.5): "
                   f"{', '.join(display_name(w) for w in weak)}")
    gating = doc.get("filter", {}).get("gating") or {}
    if gating:
        out.append("filter gating (accepted / rejected scalars): " + ", ".join(
            f"{k} {v['accepted']}/{v['rejected']}" for k, v in gating.items() if v.get("used")))
    for k in ("smoother", "filter"):
        q = doc.get(k, {}).get("quality")
        if q:
            out += [f"{k} {line}" if i == 0 else line
                    for i, line in enumerate(summary_lines(q))]
    return "\n".join(out)
