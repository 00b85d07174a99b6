"""The two-level pipeline (memscal.pipeline, `memscal pipeline`): bench -> dynamic ->
free-inertial verification, end to end on simulated matched pairs written as files."""

import json

import numpy as np
import pytest

from memscal.bench import write_bench_log
from memscal.cli.main import main
from memscal.coefficients import CoefficientSet, save_coefficients
from memscal.io.reader import read_log
from memscal.io.writer import write_log
from memscal.pipeline import VARIANT_LABELS, predicted_drift
from memscal.sim.bench import simulate_matched_pair


def _write_pair(pair, d):
    d.mkdir(parents=True, exist_ok=True)
    write_bench_log(d / "bench.mcap", pair.bench, pair.segments)
    write_log(d / "drive.mcap", pair.drive.log)
    save_coefficients(pair.truth_drive, d / "truth.json")
    return d / "bench.mcap", d / "drive.mcap", d / "truth.json"


@pytest.fixture(scope="module")
def short_pair(tmp_path_factory):
    """A raw gkv10 unit: bench session, then 740 s stationary + 15 min of driving."""
    pair = simulate_matched_pair("gkv10", seed=2, drive_s=900.0)
    return pair, _write_pair(pair, tmp_path_factory.mktemp("pair"))


def test_pipeline_command_writes_both_levels_and_the_report(short_pair, tmp_path, capsys):
    """All files written; both coefficient files load; the four variants are ordered as
    the levels should order them on a raw unit after 15 min: raw dS > 5x bench-only >
    bench + dynamic (raw gyro drift ~10 deg/h against ~0.4 deg/h left after the bench; over
    15 min the attitude and accelerometer parts still weigh in: 40 km against 3.4 km
    measured, 12x); the bench coefficients are near the truth at the bench (gyro bias within
    0.05 deg/h, its 3-sigma is smaller)."""
    pair, (bench, drive, truth) = short_pair
    out = tmp_path / "out"
    assert main(["pipeline", "--bench", str(bench), "--drive", str(drive), "--truth",
                 str(truth), "--out", str(out), "--quiet"]) == 0
    for name in ("bench.json", "dynamic_prior.json", "dynamic.json", "ds.png",
                 "verification.json", "report.md", "report.html"):
        assert (out / name).stat().st_size > 500, name
    doc = json.loads((out / "verification.json").read_text())
    rows = doc["variants"]
    assert [r["variant"] for r in rows[:4]] == list(VARIANT_LABELS)
    raw, bench_only, dyn = (rows[i]["max_ds_m"] for i in range(3))
    assert raw > 5 * bench_only and bench_only > dyn
    assert doc["bench_only_over_bench_dynamic_max_ds"] == pytest.approx(bench_only / dyn)
    from memscal.coefficients import load_coefficients

    bench_c = load_coefficients(out / "bench.json")
    assert bench_c.source_kind == "bench"
    deg_h = np.pi / 180 / 3600
    assert np.all(np.abs(bench_c.gyro.bias - pair.truth_bench.gyro.bias) < 0.05 * deg_h)
    assert load_coefficients(out / "dynamic.json").source_kind == "smoother"
    md = (out / "report.md").read_text()
    assert "(3) bench + dynamic" in md and "ds.png" in md
    printed = capsys.readouterr().out
    assert "reduced the maximum dS" in printed


@pytest.mark.slow   # ~18 s; keeps the default suite under 10 min
def test_predicted_drift_decays_from_the_estimate_at_the_start(short_pair, tmp_path):
    """Variant (4)'s drift series: zero before the start, the smoother's drift estimate of
    the start's keyframe at the start, then b0 exp(-A dt) with the identified A."""
    from memscal.graph import SmootherConfig, calibrate

    _, (_, drive, _) = short_pair
    log = read_log(drive)
    dyn = calibrate(log, SmootherConfig(), factory=None)
    start = 740.0
    g, a = predicted_drift(log, dyn, start)
    t = log.mems.time_s
    k0 = int(np.searchsorted(t, start))
    assert np.all(g[:k0] == 0) and np.all(a[:k0] == 0)
    kf = int(np.searchsorted(dyn.keyframe_time_s, start, side="right") - 1)
    np.testing.assert_allclose(g[k0], dyn.drift[kf, 3:] * np.exp(
        -dyn.coefficients.gyro.gauss_markov.A * (t[k0] - start)), rtol=1e-12)
    later = k0 + 200 * 300                          # 300 s later at 200 Hz
    np.testing.assert_allclose(
        g[later], dyn.drift[kf, 3:] * np.exp(-dyn.coefficients.gyro.gauss_markov.A
                                             * (t[later] - start)), rtol=1e-9)


def test_drive_with_factory_coefficients_applied_is_refused(short_pair, tmp_path, capsys):
    """The pipeline needs raw data: a drive log whose unit applied factory coefficients is
    an error naming the metadata field; exit 2, nothing written."""
    pair, (bench, _, _) = short_pair
    log = pair.drive.log
    log.metadata.factory_coefficients = CoefficientSet.zero().to_json()
    try:
        write_log(tmp_path / "applied.mcap", log)
    finally:
        log.metadata.factory_coefficients = None
    code = main(["pipeline", "--bench", str(bench), "--drive", str(tmp_path / "applied.mcap"),
                 "--out", str(tmp_path / "out"), "--quiet"])
    assert code == 2
    assert "factory_coefficients" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_a_drive_log_as_bench_log_is_a_clear_error(short_pair, tmp_path, capsys):
    _, (_, drive, _) = short_pair
    code = main(["pipeline", "--bench", str(drive), "--drive", str(drive), "--out",
                 str(tmp_path / "out"), "--quiet"])
    assert code == 2
    assert "not a memscal bench log" in capsys.readouterr().err


@pytest.mark.slow
def test_end_to_end_one_hour_gkv10(tmp_path):
    """The issue's end-to-end criterion on a simulated raw gkv10 unit, 1 h of driving:
    raw > 1000 km, bench-only tens of km (10-100 km), bench + dynamic at least 6x smaller
    than bench-only (the paper). Measured with benchmarks/bench_pipeline.py for seeds 1-5
    (see docs/pipeline.md); seed 1 is checked here."""
    pair = simulate_matched_pair("gkv10", seed=1, drive_s=3600.0)
    bench, drive, truth = _write_pair(pair, tmp_path / "pair")
    out = tmp_path / "out"
    assert main(["pipeline", "--bench", str(bench), "--drive", str(drive), "--truth",
                 str(truth), "--out", str(out), "--quiet"]) == 0
    rows = json.loads((out / "verification.json").read_text())["variants"]
    raw, bench_only, dyn, with_models = (rows[i]["max_ds_m"] for i in range(4))
    assert raw > 1e6
    assert 1e4 <= bench_only <= 1e5
    assert bench_only / dyn >= 6.0
    assert bench_only / with_models >= 6.0
