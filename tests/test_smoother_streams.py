"""The smoother reads its streams a block at a time: after a calibration the streams' pages
are no longer resident (memscal.graph.stream_buffer), and the reference at the keyframes
assembled from the blocks equals the one computed over the whole log at once."""

from __future__ import annotations

import numpy as np

from memscal.graph.config import SmootherConfig
from memscal.graph.smoother import Smoother
from memscal.sim.drive import SimConfig, simulate
from test_stream_buffer import _resident_mb


def _smoother(driving_s: float, **cfg) -> Smoother:
    log = simulate(SimConfig(profile="gkv10-bench", driving_s=driving_s,
                             stationary_s=60.0, seed=4)).log
    cal = Smoother(log.metadata, SmootherConfig(chunk_keyframes=40, **cfg))
    cal.add(log.mems, log.reference, log.reference_imu)
    return cal


def test_after_a_calibration_the_streams_are_not_resident():
    cal = _smoother(300.0)
    cal.step()
    cal.finish()
    arrays = [v for buf in (cal._mems, cal._ref, cal._rimu)
              for v in buf.get().__dict__.values() if isinstance(v, np.ndarray)]
    resident, mapped = _resident_mb(arrays)
    assert mapped > 10.0                     # ~360 s of 200-Hz MEMS and 100-Hz reference
    assert resident < 0.05 * mapped


def test_the_blocks_reference_equals_the_whole_logs():
    cal = _smoother(200.0)
    cal._flush_clocks()
    kf = cal._keyframes(final=True)
    n = kf.size - 1
    assert len(cal._final_ranges(n)) > 3
    joined = cal._keyframe_reference(kf)
    whole = cal._static(kf, 0, n)["ref"]
    for name, want in whole.__dict__.items():
        got = joined.__dict__[name]
        assert got.shape == want.shape, name
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-12 * max(1.0, np.abs(want).max()),
                                   err_msg=name)
