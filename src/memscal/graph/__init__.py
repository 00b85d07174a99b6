"""Dynamic calibration by factor-graph smoothing (GTSAM): MEMS preintegration factors tied
to reference attitude, velocity, position and increment factors, with bias, Gauss-Markov
drift and calibration (bias, scale-factor and misalignment) variables, solved by gtsam's QR
elimination chunk by chunk (elimination: the square-root smoothing iSAM2 is built on, with
~7 kB of conditionals per keyframe instead of iSAM2's ~180 kB tree).

Modules: config (SmootherConfig), elimination (ChunkedElimination, solve_linear), problem
(log -> keyframes and reference in ECEF), factors (the native gtsam factors), prior (factory
coefficients and noise model), smoother (Smoother, solve_batch_lm), stream (calibrate,
calibrate_file: the one path of a calibration), result (CalibrationResult,
compare_with_truth).
"""

from memscal.graph.config import SmootherConfig
from memscal.graph.smoother import PartialEstimate, Smoother, solve_batch_lm
from memscal.graph.stream import calibrate, calibrate_file

__all__ = ["PartialEstimate", "Smoother", "SmootherConfig", "calibrate", "calibrate_file",
           "solve_batch_lm"]
