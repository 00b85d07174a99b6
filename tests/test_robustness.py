"""Both estimators on logs that memscal's own simulator would not make (the independent
simulation mode): separate clocks, sub-sample phases, stamp jitter, stored offsets,
reference outages. One seed each (benchmarks/bench_robustness.py runs five per row and all
rows); the bounds are those of a consistent estimator on one draw: >= 23 of 24 coefficients
within 3 sigma and NEES below the chi-square(24) 99.9 % point, 51.2. Before the exact time
handling these logs gave NEES of 10^3..10^6."""

import functools
import json
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest

from memscal.ekf import EkfConfig, run_ekf
from memscal.ekf.result import coefficient_vector as ekf_vector
from memscal.graph import SmootherConfig, calibrate
from memscal.graph.result import compare_with_truth
from memscal.sim.independent import IndependentConfig, StreamTiming, simulate_independent

NEES_999 = 51.2


@functools.lru_cache(maxsize=8)
def _sim(name: str):
    cases = {
        "phase_5ms": {"mems": StreamTiming(100.0, phase_s=5e-3)},
        "offset_+20us": {"declare_mems_offset": 20e-6},
        "jitter_0.7ms": {"mems": StreamTiming(200.0, jitter_s=0.7e-3)},
        "outage": {"reference_outages": ((400.0, 30.0),),
                   "reference_imu_outages": ((400.0, 30.0),)},
        "outage_no_rimu": {"reference_outages": ((400.0, 30.0),), "reference_imu": None},
    }
    return simulate_independent(IndependentConfig(seed=2, driving_s=600.0, stationary_s=120.0,
                                                  **cases[name]))


def _smoother(sim):
    res = calibrate(sim.log, SmootherConfig())
    cmp = compare_with_truth(res, sim.truth)
    return res, cmp["within_3_sigma"], cmp["nees"]


def _filter(sim):
    res = run_ekf(sim.log, EkfConfig())
    err = ekf_vector(res.coefficients) - ekf_vector(sim.truth)
    cov = res.calibration_covariance
    within = int(np.sum(np.abs(err) <= 3.0 * np.sqrt(np.diag(cov))))
    return res, within, float(err @ np.linalg.solve(cov, err))


@pytest.mark.parametrize("name", ["phase_5ms", "offset_+20us", "jitter_0.7ms", "outage",
                                  "outage_no_rimu"])
@pytest.mark.parametrize("estimator", ["smoother", "filter"])
def test_estimators_stay_consistent(name, estimator):
    """On cae6314 (before exact time handling), the same logs gave: phase_5ms (the MEMS at
    100 Hz half a sample after the reference IMU) smoother NEES 3.9e5, 18/24; offset_+20us
    (a stored MEMS offset the stamps do not have, so every keyframe fell 20 us inside a
    reference IMU sample) smoother 1.6e6; jitter_0.7ms (0.7 ms stamp scatter at 200 Hz, now
    regularized against the counter) smoother 3.7e5, 7/24, filter 752 with 508 of 719
    increment updates dropped by its 1.5x gap rule; outage (30 s without the reference and
    its IMU) an IndeterminateSystemException; outage_no_rimu smoother 5.4e6, 4/24. The old
    filter passed phase, offset and outage: those cases guard the new epochs here."""
    sim = _sim(name)
    res, within, nees = (_smoother if estimator == "smoother" else _filter)(sim)
    assert within >= 23
    assert nees < NEES_999
    q = res.report["quality"]
    assert q["verdict"] == "pass", q["reasons"]
    if name.startswith("outage"):
        t = res.report["timing"]
        assert t["reference_outages_s"] == [pytest.approx([400.0, 430.01], abs=0.011)]
        without = t.get("keyframes_without_reference", t.get("epochs_without_reference"))
        assert 28 <= without <= 30
    if name == "jitter_0.7ms":
        clock = res.report["timing"]["clocks"]["mems"]
        assert clock["regularized"] and clock["numbered_by"] == "counter"
        assert clock["jitter_rms_s"] == pytest.approx(0.7e-3, rel=0.1)


def test_a_filter_on_jittered_stamps_keeps_its_increment_updates():
    """The old gap rule (any MEMS step above 1.5x nominal) dropped 508 of 719 increment
    updates of this log; with the stamps regularized none is skipped."""
    res, _, _ = _filter(_sim("jitter_0.7ms"))
    g = res.report["ekf"]["gating"]
    assert g["theta"]["skipped_mems_gap"] == 0 and g["va"]["skipped_mems_gap"] == 0


def test_command_line_applies_the_stored_offset_as_the_library_does(tmp_path):
    """MEMS stamps 40 ms late with the offset declared: ``memscal calibrate`` streams the
    file through the same path as ``graph.calibrate`` on the log in memory (it used to
    ignore the offset: 40 ms of lag in a turn)."""
    from memscal.coefficients import load_coefficients, save_coefficients
    from memscal.compare import coefficient_vector
    from memscal.io.writer import write_log

    sim = simulate_independent(IndependentConfig(
        seed=5, driving_s=300.0, stationary_s=60.0, mems=StreamTiming(200.0, stamp_delay_s=0.04)))
    assert sim.log.metadata.mems_time_offset_s == pytest.approx(-0.04)
    log_path, truth_path, out = tmp_path / "d.mcap", tmp_path / "t.json", tmp_path / "r.json"
    write_log(log_path, sim.log)
    save_coefficients(sim.truth, truth_path)
    proc = subprocess.run([sys.executable, "-m", "memscal", "calibrate", str(log_path),
                           "--out", str(out), "--truth", str(truth_path), "--quiet"],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "fit: PASS" in proc.stdout
    doc = json.loads(out.read_text())
    assert doc["report"]["truth_comparison"]["nees"] < NEES_999
    lib = calibrate(sim.log, SmootherConfig())
    d = (coefficient_vector(load_coefficients(out)) - lib.calibration) / lib.sigma
    assert np.abs(d).max() < 0.01


@pytest.mark.slow
@pytest.mark.parametrize("against", ["ins", "gnss"])
def test_every_entry_point_gives_the_same_coefficients(tmp_path, against):
    """One log with a stored MEMS time offset (stamps 40 ms late): the library on the log in
    memory, ``memscal calibrate`` on the file, ``compare``'s smoother and a service job give
    the same coefficients. The library and compare solve the log in memory, the command and
    the service stream the file; all run graph.stream's one path, so they agree to round-off
    (0.001 sigma is far below any change of model or setting: 0.01 sigma moves under a
    changed chunk size). Also for the same log without its reference INS (calibrated
    against its GNSS fixes: one alignment and offset search in every entry point)."""
    from memscal.coefficients import CoefficientSet, load_coefficients
    from memscal.compare import coefficient_vector, run_comparison
    from memscal.io.reader import read_log
    from memscal.io.writer import write_log
    from memscal.service.client import Client
    from memscal.service.launch import ServiceProcess

    sim = simulate_independent(IndependentConfig(
        seed=5, driving_s=300.0, stationary_s=60.0, mems=StreamTiming(200.0, stamp_delay_s=0.04)))
    log = sim.log if against == "ins" else replace(sim.log, reference=None, reference_imu=None)
    log_path, out = tmp_path / "d.mcap", tmp_path / "r.json"
    write_log(log_path, log)
    lib = calibrate(log, SmootherConfig())
    assert lib.report["reference_kind"] == against
    found = {}
    proc = subprocess.run([sys.executable, "-m", "memscal", "calibrate", str(log_path),
                           "--out", str(out), "--quiet"], capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr
    found["calibrate command"] = coefficient_vector(load_coefficients(out))
    cmp = run_comparison(read_log(log_path))
    found["compare"] = cmp.estimates["smoother"].value
    svc = ServiceProcess(tmp_path / "data", instance="svc-same")
    try:
        svc.start()
        with Client([svc.endpoint], timeout_s=60) as c:
            job = c.submit(log_path, unit=sim.log.metadata.unit_serial)
            assert c.wait(job["id"], timeout_s=300)["state"] == "done"
            found["service"] = coefficient_vector(CoefficientSet.from_json(c.result(job["id"])))
    finally:
        svc.stop()
    for where, v in found.items():
        d = np.abs(v - lib.calibration) / lib.sigma
        assert d.max() < 1e-3, f"{where}: {d.max():.2e} sigma from the library's result"
