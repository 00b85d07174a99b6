"""Shared fixtures: simulated drives are cached per session (a 1-hour drive takes ~5 s)."""

import copy
import functools
import os
import tempfile

import pytest

from memscal.io.records import ReferenceNav
from memscal.sim.drive import SimConfig, simulate
from pg_helpers import pg_dsn, pg_server  # noqa: F401  (the PostgreSQL store fixtures)
from s3_helpers import moto_s3, s3_bucket  # noqa: F401 (fixtures)


def pytest_configure(config):
    """The services and clients of a test process share a trust list of their own
    (memscal.service.identity), not the user's ~/.config/memscal/trust.json."""
    os.environ["MEMSCAL_TRUST"] = os.path.join(tempfile.mkdtemp(prefix="memscal-trust-"),
                                               "trust.json")


@functools.lru_cache(maxsize=8)
def cached_simulation(profile: str = "ideal", seed: int = 1, driving_s: float = 3600.0,
                      lever_arm_m: tuple = (0.0, 0.0, 0.0), stationary_s: float = 740.0):
    return simulate(SimConfig(profile=profile, seed=seed, driving_s=driving_s,
                              lever_arm_m=lever_arm_m, stationary_s=stationary_s))


def with_truth_reference(result):
    """A copy of the simulated log whose reference solution is the error-free truth."""
    tr = result.trajectory
    log = copy.copy(result.log)
    log.reference = ReferenceNav(tr.time_s, tr.lat_rad, tr.lon_rad, tr.height_m,
                                 tr.vel_ned_m_s, tr.quat_bn)
    return log


@pytest.fixture(scope="session")
def ideal_drive():
    return cached_simulation("ideal", 1)


def ideal_keyframe_measurements(driving_s: float, stationary_s: float, seed: int = 3):
    """An ideal IMU's drive with the true reference, prepared by the smoother as its
    first pass would: the measurements ``m`` of every keyframe interval
    (memscal.graph.Smoother._measurements) and the number of intervals."""
    from memscal.graph import Smoother, SmootherConfig

    sim = cached_simulation("ideal", seed, driving_s, (0.0, 0.0, 0.0), stationary_s)
    log = with_truth_reference(sim)
    cal = Smoother(log.metadata, SmootherConfig())
    cal.add(log.mems, log.reference, log.reference_imu)
    cal._flush_clocks()
    kf = cal._keyframes(final=True)
    n = kf.size - 1
    return cal._measurements(kf, cal._final_ranges(n), cal.lin), n
