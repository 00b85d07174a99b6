"""The coefficients file: one versioned JSON schema for every producer and consumer
(simulator truth, smoother, Kalman filter, bench stage, service). See docs/coefficients.md.

Error model, in sensor axes (FRD), SI units::

    w_meas = (I + Kg) w_true + bg + bg_gm(t) + n_g      (rad/s)
    f_meas = (I + Ka) f_true + ba + ba_gm(t) + n_a      (m/s^2)

Kg, Ka: 3x3, diagonal = scale-factor errors, off-diagonal = axis misalignments (the paper's
skews: K[i, j] is the sensitivity of axis i to the true rate about axis j). bg, ba: systematic
biases. b_gm: per-axis first-order Gauss-Markov drift, db/dt = -A b + G w with w unit white
noise, A in 1/s, steady-state sigma = G / sqrt(2A) (the paper's eq. 6). n: white noise with
density ``noise_density`` (rad/s/sqrt(Hz) = rad/sqrt(s), m/s^2/sqrt(Hz) = m/s/sqrt(s)).

The matrices are relative to a mounting (the rotation MEMS case -> reference body): the
document's ``mounting`` where it has one (a calibration that estimated it, memscal.mounting),
else the declared mounting of the log the coefficients came from.

Public names: GaussMarkov, SensorCoefficients, Mounting, CoefficientSet, load_coefficients,
save_coefficients, COEFFICIENT_NAMES, SCHEMA_NAME, SCHEMA_VERSION.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import Any

import numpy as np

from memscal import __version__
from memscal.errors import CoefficientsError
from memscal.jsonfile import read_json, to_json_types, write_text_atomic

SCHEMA_NAME = "memscal.coefficients"
#: Major version: readers refuse files of another major version.
SCHEMA_VERSION = 1

MODEL_TEXT = (
    "w_meas = (I + Kg) w_true + bg + bg_gm(t) + n_g [rad/s]; "
    "f_meas = (I + Ka) f_true + ba + ba_gm(t) + n_a [m/s^2]; sensor axes FRD; "
    "K[i,j] = sensitivity of axis i to true input about axis j (diagonal: scale-factor error, "
    "off-diagonal: misalignment); b_gm: first-order Gauss-Markov, db/dt = -A b + G w, "
    "sigma = G / sqrt(2 A)"
)

UNITS = {
    "gyro.bias": "rad/s",
    "gyro.matrix": "1 (dimensionless)",
    "gyro.gauss_markov.A": "1/s",
    "gyro.gauss_markov.G": "rad/s^1.5 (rad/s per sqrt(s))",
    "gyro.gauss_markov.sigma": "rad/s",
    "gyro.noise_density": "rad/sqrt(s)",
    "accel.bias": "m/s^2",
    "accel.matrix": "1 (dimensionless)",
    "accel.gauss_markov.A": "1/s",
    "accel.gauss_markov.G": "m/s^2.5 (m/s^2 per sqrt(s))",
    "accel.gauss_markov.sigma": "m/s^2",
    "accel.noise_density": "m/s/sqrt(s)",
}

SOURCE_KINDS = ("truth", "factory", "bench", "smoother", "ekf", "onboard", "user")

#: The 24 estimated coefficients, in the order of every calibration vector and covariance
#: in memscal (the smoother's C, comparisons, reports): gyro bias, accel bias, then the
#: gyro and accel matrices row by row. Names are the document's fields with indices.
COEFFICIENT_NAMES: tuple[str, ...] = tuple(
    [f"gyro.bias[{i}]" for i in range(3)] + [f"accel.bias[{i}]" for i in range(3)]
    + [f"gyro.matrix[{i}][{j}]" for i in range(3) for j in range(3)]
    + [f"accel.matrix[{i}][{j}]" for i in range(3) for j in range(3)])


def _vec(value, name: str, shape: tuple[int, ...]) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise CoefficientsError(f"field '{name}': not a numeric array ({exc})") from None
    if arr.shape != shape:
        raise CoefficientsError(f"field '{name}': expected shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise CoefficientsError(f"field '{name}': contains NaN or inf")
    return arr


def _opt_vec(value, name: str, shape: tuple[int, ...]) -> np.ndarray | None:
    return None if value is None else _vec(value, name, shape)


def _tolist(a: np.ndarray | None):
    return None if a is None else np.asarray(a, dtype=float).tolist()


@dataclass
class GaussMarkov:
    """Per-axis first-order Gauss-Markov drift: db/dt = -A b + G w (w unit white noise).

    A: (3,) drift coefficient = 1 / correlation time, 1/s
    G: (3,) diffusion, sensor unit per sqrt(s) (G = sigma * sqrt(2 A), eq. 6)
    sigma: (3,) steady-state standard deviation, sensor unit (rad/s or m/s^2)
    A_sigma, G_sigma: optional 1-sigma uncertainties of A and G
    """

    A: np.ndarray
    G: np.ndarray
    sigma: np.ndarray
    A_sigma: np.ndarray | None = None
    G_sigma: np.ndarray | None = None

    @classmethod
    def from_sigma_tau(cls, sigma, tau_s) -> GaussMarkov:
        """Build from steady-state sigma (sensor unit) and correlation time tau (s)."""
        sigma = np.broadcast_to(np.asarray(sigma, dtype=float), (3,)).copy()
        a = 1.0 / np.broadcast_to(np.asarray(tau_s, dtype=float), (3,))
        return cls(A=a, G=sigma * np.sqrt(2.0 * a), sigma=sigma)

    @property
    def tau_s(self) -> np.ndarray:
        """Correlation time 1/A, s."""
        return 1.0 / self.A

    def to_json(self) -> dict[str, Any]:
        out = {"A": _tolist(self.A), "G": _tolist(self.G), "sigma": _tolist(self.sigma)}
        if self.A_sigma is not None:
            out["A_sigma"] = _tolist(self.A_sigma)
        if self.G_sigma is not None:
            out["G_sigma"] = _tolist(self.G_sigma)
        return out

    @classmethod
    def from_json(cls, d: dict[str, Any], prefix: str) -> GaussMarkov:
        try:
            gm = cls(A=_vec(d["A"], f"{prefix}.A", (3,)), G=_vec(d["G"], f"{prefix}.G", (3,)),
                     sigma=_vec(d["sigma"], f"{prefix}.sigma", (3,)),
                     A_sigma=_opt_vec(d.get("A_sigma"), f"{prefix}.A_sigma", (3,)),
                     G_sigma=_opt_vec(d.get("G_sigma"), f"{prefix}.G_sigma", (3,)))
        except KeyError as exc:
            raise CoefficientsError(f"field '{prefix}.{exc.args[0]}' is missing") from None
        if np.any(gm.A <= 0) or np.any(gm.sigma < 0):
            raise CoefficientsError(f"field '{prefix}': A must be > 0 and sigma >= 0")
        return gm


@dataclass
class SensorCoefficients:
    """Coefficients of one sensor triad (gyro: rad/s; accel: m/s^2), see module docstring."""

    bias: np.ndarray = field(default_factory=lambda: np.zeros(3))
    matrix: np.ndarray = field(default_factory=lambda: np.zeros((3, 3)))
    bias_sigma: np.ndarray | None = None
    matrix_sigma: np.ndarray | None = None
    gauss_markov: GaussMarkov | None = None
    noise_density: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.bias = np.asarray(self.bias, dtype=float).reshape(3)
        self.matrix = np.asarray(self.matrix, dtype=float).reshape(3, 3)

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {"bias": _tolist(self.bias), "matrix": _tolist(self.matrix)}
        if self.bias_sigma is not None:
            out["bias_sigma"] = _tolist(self.bias_sigma)
        if self.matrix_sigma is not None:
            out["matrix_sigma"] = _tolist(self.matrix_sigma)
        out["gauss_markov"] = None if self.gauss_markov is None else self.gauss_markov.to_json()
        out["noise_density"] = _tolist(self.noise_density)
        return out

    @classmethod
    def from_json(cls, d: Any, prefix: str) -> SensorCoefficients:
        if not isinstance(d, dict):
            raise CoefficientsError(f"field '{prefix}': expected an object")
        for key in ("bias", "matrix"):
            if key not in d:
                raise CoefficientsError(f"field '{prefix}.{key}' is missing")
        gm = d.get("gauss_markov")
        return cls(
            bias=_vec(d["bias"], f"{prefix}.bias", (3,)),
            matrix=_vec(d["matrix"], f"{prefix}.matrix", (3, 3)),
            bias_sigma=_opt_vec(d.get("bias_sigma"), f"{prefix}.bias_sigma", (3,)),
            matrix_sigma=_opt_vec(d.get("matrix_sigma"), f"{prefix}.matrix_sigma", (3, 3)),
            gauss_markov=None if gm is None else GaussMarkov.from_json(
                gm, f"{prefix}.gauss_markov"),
            noise_density=_opt_vec(d.get("noise_density"), f"{prefix}.noise_density", (3,)),
        )


@dataclass
class Mounting:
    """The rotation MEMS case -> reference body the matrices are relative to.

    rpy_rad: (3,) roll, pitch, yaw, rad (memscal.nav.transform.euler_to_dcm);
    sigma_rad: (3,) or None, 1-sigma of the rotation error about the MEMS axes, rad (the
    rotation vector of c_est^T c_true, memscal.mounting.rotation_error);
    estimated: whether a calibration estimated it (else it is the log's declared one);
    lever_arm_m, lever_arm_sigma_m: (3,) or None, the MEMS sensor's position relative to the
    reference point in reference body axes, m, where a calibration estimated it
    (``--estimate lever-arm``), with its 1-sigma.
    """

    rpy_rad: np.ndarray
    sigma_rad: np.ndarray | None = None
    estimated: bool = False
    lever_arm_m: np.ndarray | None = None
    lever_arm_sigma_m: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.rpy_rad = np.asarray(self.rpy_rad, dtype=float).reshape(3)

    def to_json(self) -> dict[str, Any]:
        return {"rpy_rad": _tolist(self.rpy_rad), "sigma_rad": _tolist(self.sigma_rad),
                "estimated": bool(self.estimated), "lever_arm_m": _tolist(self.lever_arm_m),
                "lever_arm_sigma_m": _tolist(self.lever_arm_sigma_m)}

    @classmethod
    def from_json(cls, d: Any) -> Mounting:
        if not isinstance(d, dict):
            raise CoefficientsError("field 'mounting': expected an object")
        if "rpy_rad" not in d:
            raise CoefficientsError("field 'mounting.rpy_rad' is missing")
        est = d.get("estimated", False)
        if not isinstance(est, bool):
            raise CoefficientsError("field 'mounting.estimated': expected true or false")
        return cls(_vec(d["rpy_rad"], "mounting.rpy_rad", (3,)),
                   _opt_vec(d.get("sigma_rad"), "mounting.sigma_rad", (3,)), est,
                   _opt_vec(d.get("lever_arm_m"), "mounting.lever_arm_m", (3,)),
                   _opt_vec(d.get("lever_arm_sigma_m"), "mounting.lever_arm_sigma_m", (3,)))


@dataclass
class CoefficientSet:
    """Gyro and accelerometer coefficients of one unit, with provenance and free-form report."""

    gyro: SensorCoefficients = field(default_factory=SensorCoefficients)
    accel: SensorCoefficients = field(default_factory=SensorCoefficients)
    unit_serial: str = ""
    imu_model: str = ""
    source_kind: str = "user"
    source_detail: str = ""
    created_utc: str = field(
        default_factory=lambda: datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ"))
    report: dict[str, Any] = field(default_factory=dict)
    mounting: Mounting | None = None

    @classmethod
    def zero(cls, **kw) -> CoefficientSet:
        """No errors: the coefficients of an ideal unit (or 'apply nothing')."""
        return cls(**kw)

    def to_json(self) -> dict[str, Any]:
        return {
            "schema": SCHEMA_NAME,
            "schema_version": SCHEMA_VERSION,
            "model": MODEL_TEXT,
            "units": UNITS,
            "unit": {"serial": self.unit_serial, "imu_model": self.imu_model},
            "source": {"kind": self.source_kind, "detail": self.source_detail,
                       "software": f"memscal {__version__}", "created_utc": self.created_utc},
            "gyro": self.gyro.to_json(),
            "accel": self.accel.to_json(),
            "mounting": None if self.mounting is None else self.mounting.to_json(),
            "report": to_json_types(self.report),
        }

    @classmethod
    def from_json(cls, doc: Any, origin: str = "<document>") -> CoefficientSet:
        try:
            if not isinstance(doc, dict):
                raise CoefficientsError("top level must be a JSON object")
            if doc.get("schema") != SCHEMA_NAME:
                raise CoefficientsError(
                    f"field 'schema' is {doc.get('schema')!r}, expected {SCHEMA_NAME!r}")
            version = doc.get("schema_version")
            if not isinstance(version, int) or version != SCHEMA_VERSION:
                raise CoefficientsError(
                    f"field 'schema_version' is {version!r}; this memscal reads version "
                    f"{SCHEMA_VERSION}")
            unit = doc.get("unit") or {}
            source = doc.get("source") or {}
            return cls(
                gyro=SensorCoefficients.from_json(doc.get("gyro"), "gyro"),
                accel=SensorCoefficients.from_json(doc.get("accel"), "accel"),
                unit_serial=str(unit.get("serial", "")),
                imu_model=str(unit.get("imu_model", "")),
                source_kind=str(source.get("kind", "user")),
                source_detail=str(source.get("detail", "")),
                created_utc=str(source.get("created_utc", "")),
                report=doc.get("report") or {},
                mounting=None if doc.get("mounting") is None else Mounting.from_json(
                    doc["mounting"]),
            )
        except CoefficientsError as exc:
            raise CoefficientsError(f"{origin}: {exc}") from None


def save_coefficients(coeffs: CoefficientSet, path: str | os.PathLike) -> None:
    """Write atomically (temporary file + rename), so a reader never sees half a file."""
    write_text_atomic(path, json.dumps(coeffs.to_json(), indent=2) + "\n")


def load_coefficients(path: str | os.PathLike) -> CoefficientSet:
    """Read and check a coefficients file; errors name the file and the field."""
    doc = read_json(path, "coefficients file", CoefficientsError)
    return CoefficientSet.from_json(doc, origin=str(path))
