"""``memscal compare``: smoother vs Kalman filter vs a user's estimates on one log.

The end-to-end tests run the command as a user does (subprocess, exit codes, no traceback) on
a short simulated drive (2 min stationary + 10 min driving); the formula tests check the
difference in sigmas and the error statistics against hand computations.
"""

from __future__ import annotations

import base64
import copy
import json
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import cached_simulation
from memscal.coefficients import CoefficientSet, SensorCoefficients, save_coefficients
from memscal.compare import (
    COEFFICIENT_NAMES,
    ESTIMATE_COLUMNS,
    ONBOARD_TOPIC,
    EstimatesError,
    coefficient_vector,
    compare_estimates,
    difference_in_sigmas,
    estimate_from_coefficients,
    format_table,
    read_estimates_csv,
    read_user_estimates,
    run_comparison,
    write_estimates_mcap,
)
from memscal.io.writer import write_log

SRC = Path(__file__).resolve().parents[1] / "src"
SIM_ARGS = ("gkv10-bench", 3, 600.0, (0.0, 0.0, 0.0), 120.0)   # 12 min in all


def _command() -> list[str]:
    return [sys.executable, "-m", "memscal", "compare"]


def compare(*args, timeout: float = 300) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(SRC))
    proc = subprocess.run([*_command(), *map(str, args), "--quiet"], capture_output=True,
                          text=True, env=env, timeout=timeout)
    assert "Traceback" not in proc.stderr, proc.stderr
    return proc


def _write_csv(path: Path, times, values: np.ndarray, sigmas: np.ndarray, cols) -> None:
    with open(path, "w") as fh:
        fh.write("# on-board filter output, SI units\n")
        fh.write(",".join(["time_s", *cols, *[c + "_sigma" for c in cols]]) + "\n")
        for t, v, s in zip(times, values, sigmas, strict=True):
            fh.write(",".join(repr(float(x)) for x in [t, *v, *s]) + "\n")


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("compare")
    sim = cached_simulation(*SIM_ARGS)
    write_log(d / "drive.mcap", sim.log)
    save_coefficients(sim.truth, d / "truth.json")
    tv = coefficient_vector(sim.truth)
    rng = np.random.default_rng(5)
    # a CSV series: biases and the yaw scale factor, converging
    cols = [*ESTIMATE_COLUMNS[:6], "kg_zz"]
    idx = [*range(6), COEFFICIENT_NAMES.index("gyro.matrix[2][2]")]
    times = np.arange(130.0, 720.0, 10.0)
    sig = np.array([1e-7] * 3 + [1e-4] * 3 + [1e-5])
    sigmas = np.array([sig * (1 + 5 * math.exp(-k / 10)) for k in range(times.size)])
    values = tv[idx] + sigmas * rng.standard_normal(sigmas.shape)
    _write_csv(d / "onboard.csv", times, values, sigmas, cols)
    # a coefficients file: the truth, perturbed
    user = copy.deepcopy(sim.truth)
    user.gyro.bias = user.gyro.bias + 2e-7
    user.gyro.bias_sigma = np.full(3, 1e-7)
    user.source_kind = "onboard"
    save_coefficients(user, d / "onboard.json")
    save_coefficients(CoefficientSet(source_kind="factory"), d / "factory.json")
    return {"dir": d, "sim": sim, "csv_values": values, "csv_sigmas": sigmas, "csv_idx": idx}


# ----------------------------------------------------------------------------- end to end
@pytest.mark.slow   # ~28 s; the other CLI end-to-end test stays in the default suite
def test_cli_end_to_end_with_truth_report_and_csv_estimates(files):
    d = files["dir"]
    out, report = d / "cmp.json", d / "report" / "cmp.html"
    proc = compare(d / "drive.mcap", "--out", out, "--truth", d / "truth.json",
                   "--ekf-estimates", d / "onboard.csv", "--report", report)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    for text in ("gyro bias", "deg/h", "free-inertial dS", "smoother", "filter", "run times"):
        assert text in proc.stdout
    doc = json.loads(out.read_text())
    assert doc["schema"] == "memscal.compare" and doc["schema_version"] == 1
    rows = doc["coefficients"]
    assert [r["name"] for r in rows] == list(COEFFICIENT_NAMES)
    truth = coefficient_vector(files["sim"].truth)
    for i, r in enumerate(rows):
        for k in ("filter", "smoother"):
            assert math.isfinite(r[k]["value"]) and r[k]["sigma"] > 0, (r["name"], k)
        f, s = r["filter"], r["smoother"]
        dz = r["differences"]["smoother_minus_filter"]["in_sigmas"]
        assert dz == pytest.approx((s["value"] - f["value"])
                                   / math.hypot(f["sigma"], s["sigma"]), rel=1e-12)
        assert r["truth"] == pytest.approx(truth[i], rel=1e-12, abs=1e-300)
        e = r["errors"]["smoother"]
        assert e["value"] == pytest.approx(s["value"] - truth[i], rel=1e-9, abs=1e-20)
        assert e["in_own_sigmas"] == pytest.approx(e["value"] / s["sigma"], rel=1e-9)
    # the user's final estimate is the CSV's last row; K terms it did not give are null
    for j, i in enumerate(files["csv_idx"]):
        assert rows[i]["user"]["value"] == pytest.approx(files["csv_values"][-1, j], rel=1e-15)
        assert rows[i]["user"]["sigma"] == pytest.approx(files["csv_sigmas"][-1, j], rel=1e-15)
        assert math.isfinite(rows[i]["differences"]["user_minus_smoother"]["in_sigmas"])
    assert rows[COEFFICIENT_NAMES.index("accel.matrix[0][0]")]["user"]["value"] is None
    assert doc["estimators"]["user"]["format"] == "csv"
    assert doc["estimators"]["user"]["epochs"] == files["csv_values"].shape[0]
    # per-group summaries and the ratio smoother / filter
    for g in ("gyro_bias", "accel_bias", "gyro_matrix", "accel_matrix"):
        grp = doc["groups"][g]
        for k in ("filter", "smoother"):
            assert grp["estimates"][k]["rms_error"] > 0
            assert grp["estimates"][k]["nees_from"] == "covariance"
        assert grp["smoother_over_filter"]["rms_error"] == pytest.approx(
            grp["estimates"]["smoother"]["rms_error"] / grp["estimates"]["filter"]["rms_error"])
    # dS for every set, factory-applied data: the as-logged set is the factory one
    sets = doc["free_inertial"]["sets"]
    assert list(sets) == ["as_logged", "filter", "smoother", "truth", "user"]
    assert doc["free_inertial"]["start_s"] == pytest.approx(120.0, abs=0.01)
    for k, v in sets.items():
        assert v["max_ds_m"] >= v["final_ds_m"] > 0, k
        assert v["equivalent_gyro_drift_rad_s"] > 0
        assert len(v["curve"]["ds_m"]) == len(v["curve"]["time_since_start_s"]) > 10
    # the calibration pays off over the raw (factory-applied) data
    assert sets["smoother"]["max_ds_m"] < sets["as_logged"]["max_ds_m"]
    assert sets["filter"]["max_ds_m"] < sets["as_logged"]["max_ds_m"]
    assert doc["run_times_s"]["smoother"] > 0 and doc["run_times_s"]["filter"] > 0
    assert doc["smoother"]["observability"]["posterior_over_prior_sigma"]
    assert doc["filter"]["gating"]["position"]["accepted"] > 0
    hist = doc["histories"]
    assert set(hist) == {"filter", "smoother", "user"}
    assert len(hist["filter"]["value"][0]) == 24 and len(hist["smoother"]["sigma"][0]) == 24
    # the HTML report: self-contained, images embedded, units named, PNGs next to it
    html = report.read_text()
    assert html.count("data:image/png;base64,") == 3
    assert not re.search(r"(src|href)=[\"']?(https?:)?//", html)
    for text in ("deg/h", "mg", "ppm", "Run times", "observability", "gating",
                 "gyro.matrix[2][2]"):
        assert text in html, text
    for stem in ("estimates", "ds", "sigmas"):
        png = report.with_name(f"cmp_{stem}.png")
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert base64.b64encode(png.read_bytes()).decode() in html


def test_cli_with_coefficients_file_estimates_and_factory(files):
    d = files["dir"]
    out = d / "cmp2.json"
    proc = compare(d / "drive.mcap", "--out", out, "--ekf-estimates", d / "onboard.json",
                   "--factory", d / "factory.json")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    doc = json.loads(out.read_text())
    assert doc["estimators"]["user"]["format"] == "coefficients"
    assert doc["estimators"]["user"]["kind"] == "onboard"
    truth = coefficient_vector(files["sim"].truth)
    for i, r in enumerate(doc["coefficients"]):
        assert r["truth"] is None and "errors" not in r
        expect = truth[i] + (2e-7 if i < 3 else 0.0)
        assert r["user"]["value"] == pytest.approx(expect, rel=1e-12, abs=1e-300)
        assert r["user"]["sigma"] == (1e-7 if i < 3 else None)
        u, s = r["user"], r["smoother"]
        z = r["differences"]["user_minus_smoother"]["in_sigmas"]
        # a missing sigma counts as 0 in the combined sigma
        assert z == pytest.approx((u["value"] - s["value"])
                                  / math.hypot(u["sigma"] or 0.0, s["sigma"]), rel=1e-12)
    assert list(doc["free_inertial"]["sets"]) == ["as_logged", "factory", "filter",
                                                   "smoother", "user"]
    assert doc["inputs"]["factory"].endswith("factory.json")


def test_cli_malformed_csv_exits_2_naming_file_and_line(files, tmp_path):
    bad = tmp_path / "bad.csv"
    head = ",".join(["time_s", *ESTIMATE_COLUMNS[:6]])
    bad.write_text(f"{head}\n1.0,0,0,0,0,0,0\n2.0,0,0,oops,0,0,0\n")
    proc = compare(files["dir"] / "drive.mcap", "--out", tmp_path / "x.json",
                   "--ekf-estimates", bad, timeout=60)
    assert proc.returncode == 2
    assert str(bad) in proc.stderr and "line 3" in proc.stderr
    assert "gyro_bias_z_rad_s" in proc.stderr and "oops" in proc.stderr
    assert proc.stderr.startswith("memscal compare: error:")
    assert not (tmp_path / "x.json").exists()


# ------------------------------------------------------------------------ formula checks
def _set(gb, gbs, ab, abs_, gm, gms, am, ams, kind) -> CoefficientSet:
    return CoefficientSet(
        gyro=SensorCoefficients(bias=gb, matrix=gm, bias_sigma=gbs, matrix_sigma=gms),
        accel=SensorCoefficients(bias=ab, matrix=am, bias_sigma=abs_, matrix_sigma=ams),
        source_kind=kind)


def test_difference_in_sigmas_against_hand_computation():
    z9 = np.zeros((3, 3))
    f_km = z9.copy()
    f_km[2, 1] = 100e-6
    s_km = z9.copy()
    s_km[2, 1] = 108e-6
    filt = _set([1e-6, 1e-6, 0.0], [3e-7, 3e-7, 1e-7], [0.01, 0.0, 0.0], [0.001] * 3,
                z9, np.full((3, 3), 1e-5), f_km, np.full((3, 3), 6e-6), "ekf")
    smoo = _set([1e-6, 2e-6, 0.0], [3e-7, 4e-7, 1e-7], [0.0115, 0.0, 0.0], [0.002] * 3,
                z9, np.full((3, 3), 1e-5), s_km, np.full((3, 3), 8e-6), "smoother")
    truth = _set([1e-6, 1.5e-6, 0.0], None, [0.011, 0.0, 0.0], None, z9, None, z9, None,
                 "truth")
    out = compare_estimates({"filter": estimate_from_coefficients(filt, "filter"),
                             "smoother": estimate_from_coefficients(smoo, "smoother")}, truth)
    rows = {r["name"]: r for r in out["coefficients"]}
    # gyro.bias[1]: (2e-6 - 1e-6) / sqrt(0.3e-6^2 + 0.4e-6^2) = 1e-6 / 0.5e-6 = 2
    r = rows["gyro.bias[1]"]
    assert r["differences"]["smoother_minus_filter"]["value"] == pytest.approx(1e-6)
    assert r["differences"]["smoother_minus_filter"]["in_sigmas"] == pytest.approx(2.0)
    # errors: filter 1e-6 - 1.5e-6 = -0.5e-6 = -5/3 own sigmas; smoother +0.5e-6 = +1.25
    assert r["errors"]["filter"]["value"] == pytest.approx(-0.5e-6)
    assert r["errors"]["filter"]["in_own_sigmas"] == pytest.approx(-5.0 / 3.0)
    assert r["errors"]["smoother"]["in_own_sigmas"] == pytest.approx(1.25)
    # accel.matrix[2][1]: (108 - 100) ppm / sqrt(6^2 + 8^2) ppm = 0.8
    assert rows["accel.matrix[2][1]"]["differences"]["smoother_minus_filter"]["in_sigmas"] \
        == pytest.approx(0.8)
    # accel.bias[0]: (0.0115 - 0.01) / sqrt(0.001^2 + 0.002^2) = 0.0015 / 0.0022360679...
    assert rows["accel.bias[0]"]["differences"]["smoother_minus_filter"]["in_sigmas"] \
        == pytest.approx(0.0015 / math.sqrt(5e-6))
    assert rows["gyro.bias[0]"]["differences"]["smoother_minus_filter"]["in_sigmas"] == 0.0
    # group: gyro bias errors filter [0, -0.5e-6, 0] -> RMS 0.5e-6 / sqrt 3
    g = out["groups"]["gyro_bias"]
    assert g["estimates"]["filter"]["rms_error"] == pytest.approx(0.5e-6 / math.sqrt(3))
    assert g["estimates"]["smoother"]["rms_error"] == pytest.approx(0.5e-6 / math.sqrt(3))
    assert g["smoother_over_filter"]["rms_error"] == pytest.approx(1.0)
    # z = [0, -5/3, 0] -> RMS sqrt(25/27); NEES from the sigmas (no covariance) = 25/9
    assert g["estimates"]["filter"]["rms_error_in_own_sigmas"] == pytest.approx(
        math.sqrt(25 / 27))
    assert g["estimates"]["filter"]["nees"] == pytest.approx(25 / 9)
    assert g["estimates"]["filter"]["nees_from"] == "sigmas"
    # accel bias: filter error [-0.001, 0, 0], smoother [+0.0005, 0, 0] -> ratio 0.5
    assert out["groups"]["accel_bias"]["smoother_over_filter"]["rms_error"] == \
        pytest.approx(0.5)


def test_difference_in_sigmas_missing_values_and_sigmas():
    z = difference_in_sigmas([1.0, 1.0, np.nan, 1.0], [np.nan, 0.0, 1.0, 0.0],
                             [0.0, 0.0, 0.0, 0.0], [0.5, 2.0, 1.0, 0.0])
    assert z[0] == pytest.approx(2.0)        # missing sigma counts as 0
    assert z[1] == pytest.approx(0.5)
    assert np.isnan(z[2]) and np.isnan(z[3])  # value missing; no sigma at all


def test_names_are_the_smoothers_order():
    from memscal.graph.factors import CAL_NAMES

    assert tuple(CAL_NAMES) == COEFFICIENT_NAMES


def test_library_run_maps_the_filter_order_and_prints_a_table():
    sim = cached_simulation(*SIM_ARGS)
    partials = []
    cmp = run_comparison(sim.log, truth=sim.truth,
                         partial=lambda frac, est: partials.append((frac, est)))
    # the smoother's partial estimates (streaming chunks, then relinearization passes)
    # reach the caller with fractions of the whole run; the last one is the final estimate
    assert len(partials) > len(cmp.smoother_result.partials) > 0
    assert all(0.0 <= frac <= 0.6 for frac, _ in partials)
    assert np.allclose(partials[-1][1].calibration[:24], cmp.smoother_result.calibration)
    f = cmp.estimates["filter"]
    # the filter's covariance (its order: bg, Kg, ba, Ka) was permuted into ours
    assert np.allclose(np.sqrt(np.diag(f.covariance)), f.sigma, rtol=1e-9)
    c = cmp.ekf_result.coefficients
    assert f.value[3:6] == pytest.approx(c.accel.bias, rel=1e-15)
    assert f.value[6:15] == pytest.approx(c.gyro.matrix.ravel(), rel=1e-15)
    assert np.allclose(f.history.value[-1], f.value, rtol=1e-12, atol=1e-300)
    names = cmp.ekf_result.history.state_names
    assert np.allclose(f.history.sigma[-1, 3:6],
                       cmp.ekf_result.history.sigma[-1, [names.index("ba_x"),
                                                         names.index("ba_y"),
                                                         names.index("ba_z")]])
    s = cmp.estimates["smoother"]
    assert np.array_equal(s.value, cmp.smoother_result.calibration)
    text = format_table(cmp.document)
    assert "Kg[2][2]" in text and "deg/h" in text and "as_logged" in text


# ---------------------------------------------------------------------- user estimates
def _csv(tmp_path, text: str) -> Path:
    p = tmp_path / "e.csv"
    p.write_text(text)
    return p


HEAD = ",".join(["time_s", *ESTIMATE_COLUMNS[:6]])


@pytest.mark.parametrize(("text", "needle"), [
    ("", "empty file"),
    (f"{HEAD}\n", "no data rows"),
    (f"{HEAD}\n1,0,0,0,0,0\n", "line 2: 6 fields, the header has 7"),
    (f"{HEAD}\n1,0,0,0,0,0,inf\n", "line 2, column 'accel_bias_z_m_s2'"),
    (f"# c\n{HEAD}\n2,0,0,0,0,0,0\n2,0,0,0,0,0,0\n", "line 4, column 'time_s'"),
    (f"{HEAD},kg_zz_sigma\n1,0,0,0,0,0,0,1\n", "'kg_zz_sigma' given without"),
    (f"{HEAD},gyro_bias_x_deg_h\n1,0,0,0,0,0,0,1\n", "unknown field 'gyro_bias_x_deg_h'"),
    ("time_s,gyro_bias_x_rad_s\n1,0\n", "required field(s) missing: gyro_bias_y_rad_s"),
    (f"{HEAD},kg_xx,kg_xx\n1,0,0,0,0,0,0,0,0\n", "'kg_xx' appears twice"),
    (f"{HEAD},kg_xx,kg_xx_sigma\n1,0,0,0,0,0,0,0,-1\n",
     "line 2, column 'kg_xx_sigma': a sigma must be >= 0"),
])
def test_bad_csv_names_file_and_line(tmp_path, text, needle):
    p = _csv(tmp_path, text)
    with pytest.raises(EstimatesError) as exc:
        read_estimates_csv(p)
    assert str(p) in str(exc.value) and needle in str(exc.value), str(exc.value)


def test_csv_series_reads_history_and_final(tmp_path):
    p = _csv(tmp_path, f"{HEAD},ka_yx,ka_yx_sigma\n"
                       "10,1e-6,2e-6,3e-6,0.01,0.02,0.03,5e-5,1e-5\n\n"
                       "# a comment\n"
                       "20,1.5e-6,2e-6,3e-6,0.01,0.02,0.03,6e-5,2e-5\n")
    est = read_user_estimates(p)
    assert est.source["format"] == "csv" and est.source["epochs"] == 2
    assert est.value[0] == 1.5e-6 and est.value[5] == 0.03
    j = COEFFICIENT_NAMES.index("accel.matrix[1][0]")
    assert est.value[j] == 6e-5 and est.sigma[j] == 2e-5
    assert np.isnan(est.sigma[0]) and np.isnan(est.value[6])
    assert est.history.time_s.tolist() == [10.0, 20.0]
    assert est.history.value[0, j] == 5e-5


def test_mcap_estimates_roundtrip_and_errors(tmp_path, files):
    path = tmp_path / "onboard.mcap"
    t = np.array([100.0, 200.0, 300.0])
    fields = {c: np.full(3, 1e-6 * (k + 1)) for k, c in enumerate(ESTIMATE_COLUMNS[:6])}
    fields["kg_zz"] = np.array([1e-4, 2e-4, 1.6e-4])
    fields["kg_zz_sigma"] = np.array([5e-5, 2e-5, 1e-5])
    write_estimates_mcap(path, t, fields)
    est = read_user_estimates(path)
    assert est.source["format"] == "mcap" and est.source["topic"] == ONBOARD_TOPIC
    assert est.value[14] == 1.6e-4 and est.sigma[14] == 1e-5 and est.value[2] == 3e-6
    assert est.history.value.shape == (3, 24)
    # the calibration log itself has no such topic: the message lists what it has
    with pytest.raises(EstimatesError, match=r"no messages on topic /onboard/estimates.*"
                                             r"/mems/imu"):
        read_user_estimates(files["dir"] / "drive.mcap")
    bad = dict(fields, gyro_bias_x_rad_s=np.array([0.0, math.nan, 0.0]))
    write_estimates_mcap(tmp_path / "bad.mcap", t, bad)
    with pytest.raises(EstimatesError, match=r"bad\.mcap: topic /onboard/estimates, "
                                             r"message 2 .*field 'gyro_bias_x_rad_s'"):
        read_user_estimates(tmp_path / "bad.mcap")
    trunc = tmp_path / "trunc.mcap"
    trunc.write_bytes(path.read_bytes()[:40])
    with pytest.raises(EstimatesError, match=r"trunc\.mcap"):
        read_user_estimates(trunc)
