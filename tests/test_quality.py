"""The verdict (memscal.quality) and its likely causes (memscal.diagnose): logs whose set-up
is wrong in a known way must get ``fail`` naming that cause; a good log passes."""

import copy
import functools
import subprocess
import sys

import numpy as np
import pytest

from memscal.graph import SmootherConfig, calibrate
from memscal.graph.result import compare_with_truth
from memscal.io.records import ImuSamples
from memscal.sim.independent import IndependentConfig, StreamTiming, simulate_independent

ARM = (0.8, -0.4, -0.3)


@functools.lru_cache(maxsize=4)
def _sim(**kw):
    return simulate_independent(IndependentConfig(seed=2, driving_s=600.0, stationary_s=120.0,
                                                  **kw))


@functools.lru_cache(maxsize=4)
def _result(name: str):
    if name == "good":
        sim = _sim(lever_arm_m=ARM)
    elif name == "lever":                       # declared 0.5 m short in x
        sim = _sim(lever_arm_m=ARM, declared_lever_arm_m=(0.3, -0.4, -0.3))
    elif name == "swapped":                     # x and y channels swapped by the logger
        sim = copy.copy(_sim())
        m = sim.log.mems
        sim.log = copy.copy(sim.log)
        sim.log.mems = ImuSamples(m.time_s, m.dtheta_rad[:, [1, 0, 2]],
                                  m.dvel_m_s[:, [1, 0, 2]], m.temperature_c, m.counter)
    else:                                       # 20 ms lag, not declared
        sim = _sim(mems=StreamTiming(200.0, stamp_delay_s=0.02), declare_mems_offset=False)
    cfg = SmootherConfig(estimate_time_offset=name != "offset_held")
    return sim, calibrate(sim.log, cfg)


def test_a_good_log_passes():
    sim, res = _result("good")
    assert res.report["quality"]["verdict"] == "pass"
    assert compare_with_truth(res, sim.truth)["within_3_sigma"] >= 23
    d = res.report["diagnostics"]
    assert d["axis_mapping"]["consistent"] and not d["lever_arm"]["significant"]


def test_a_wrong_lever_arm_fails_and_is_named():
    """Declared 0.5 m short: the first reason is the lever arm, with the error found."""
    _, res = _result("lever")
    q = res.report["quality"]
    assert q["verdict"] == "fail"
    assert q["reasons"][0].startswith("lever arm")
    dl = res.report["diagnostics"]["lever_arm"]["error_reference_axes_m"]
    assert dl[0] == pytest.approx(0.5, abs=0.05) and abs(dl[1]) < 0.05


@pytest.mark.slow   # ~1 min on 2 busy cores; the default suite stays under 10 min
def test_swapped_axes_fail_and_are_named():
    _, res = _result("swapped")
    q = res.report["quality"]
    assert q["verdict"] == "fail"
    assert q["reasons"][0].startswith("axis mapping")
    assert "MEMS x measures the reference's y" in q["reasons"][0]


def test_an_undeclared_time_offset_fails_when_held_and_is_found_when_estimated():
    _, held = _result("offset_held")
    q = held.report["quality"]
    assert q["verdict"] == "fail" and q["reasons"][0].startswith("time offset")
    assert "-20.0 ms" in q["reasons"][0]
    sim, est = _result("offset_estimated")
    to = est.report["time_offset"]
    assert abs(to["estimated_s"] + 0.02) < 3.0 * to["sigma_s"]
    assert est.report["quality"]["verdict"] == "pass"
    assert compare_with_truth(est, sim.truth)["nees"] < 51.2


def test_strict_exits_3_unless_the_fit_passes(tmp_path):
    from memscal.io.writer import write_log

    for name, want in (("lever", 3), ("good", 0)):
        sim, _ = _result(name)
        path = tmp_path / f"{name}.mcap"
        write_log(path, sim.log)
        proc = subprocess.run([sys.executable, "-m", "memscal", "calibrate", str(path),
                               "--out", str(tmp_path / f"{name}.json"), "--strict",
                               "--quiet"], capture_output=True, text=True, timeout=300)
        assert proc.returncode == want, proc.stdout + proc.stderr
        assert (tmp_path / f"{name}.json").exists()
        if want:
            assert "fit: FAIL" in proc.stdout and "lever arm" in proc.stdout
            assert "--strict" in proc.stderr


def test_axis_map_words():
    from memscal.diagnose import describe_map

    assert describe_map(np.eye(3)) == "identity"
    assert "sign-flipped" in describe_map(np.diag([1.0, 1.0, -1.0]))
    c, s = np.cos(0.2), np.sin(0.2)
    assert "11.5 deg" in describe_map(np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]))


def test_a_log_too_short_to_determine_the_coefficients_says_so():
    """30 s of driving leaves 19 of the 24 coefficients of a bench-calibrated unit at the
    prior: the result names it ("little determined", weak: in the service it does not
    replace a latest that determines more) without failing a fit the data do not
    contradict; 60 s determines enough not to be weak."""
    from memscal.sim.drive import SimConfig, simulate

    short = calibrate(simulate(SimConfig(profile="gkv10-bench", seed=1, driving_s=30.0,
                                         stationary_s=30.0)).log)
    q = short.report["quality"]
    assert q["verdict"] != "fail"
    assert q["likely_causes"][0].startswith("little determined: the log determines 5 of ")
    assert q["determined"]["weak"] and q["determined"]["coefficients"] == 5
    enough = calibrate(simulate(SimConfig(profile="gkv10-bench", seed=1, driving_s=60.0,
                                          stationary_s=60.0)).log)
    assert not any("determined" in r for r in enough.report["quality"]["reasons"])
    assert not enough.report["quality"]["determined"]["weak"]


def test_a_result_that_is_the_prior_fails():
    from memscal.quality import too_little_determined

    level, text = too_little_determined({f"c{i}": 0.9 + 0.004 * i for i in range(24)})
    assert level == "fail" and text.startswith("nothing determined")
    level, _ = too_little_determined({**{f"c{i}": 0.9 for i in range(20)},
                                      **{f"d{i}": 0.3 for i in range(4)}})
    assert level == "info"
    assert too_little_determined({f"c{i}": 0.3 for i in range(24)}) is None


def test_a_family_of_few_dimensions_is_flagged_only_where_chance_cannot_explain_it():
    """Each verdict needs an effect (chi2/dim past 1.5 or 3) and significance (the chi2 past
    its 99.9 % or 99.999 % point): a 6-dimensional family at chi2/dim 1.82 (p = 0.09)
    passes; a thousand-dimensional one warns at 1.6 and fails at 3.1."""
    from memscal.quality import assess

    def verdict(c2: float, dim: int) -> str:
        return assess({"reference_imu_bias_prior": {"chi2": c2, "dim": dim}})["verdict"]

    assert verdict(1.82 * 6, 6) == "pass"
    assert verdict(24.10, 6) == "warn"                # its 99.95 % point
    assert verdict(34.67, 6) == "fail"                # its 99.9995 % point
    assert verdict(1.6 * 24, 24) == "pass"            # p = 0.03 for 24 dimensions
    assert verdict(1.6 * 1000, 1000) == "warn"
    assert verdict(3.1 * 1000, 1000) == "fail"
    # honest families of 6 and 24 dimensions: at most 0.1 % flagged (17 % and 5 % before)
    rng = np.random.default_rng(3)
    for dim in (6, 24):
        draws = rng.chisquare(dim, 20000)
        flagged = np.mean([verdict(c, dim) != "pass" for c in draws])
        assert flagged < 0.002, (dim, flagged)
