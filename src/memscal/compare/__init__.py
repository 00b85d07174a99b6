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

from memscal.coefficients import COEFFICIENT_NAMES
from memscal.compare.estimate import (
    ESTIMATE_COLUMNS,
    ESTIMATES_JSON_SCHEMA,
    GROUPS,
    ONBOARD_TOPIC,
    PAIRS,
    SCHEMA_NAME,
    SCHEMA_VERSION,
    Estimate,
    EstimateHistory,
    EstimatesError,
    coefficient_vector,
    estimate_from_coefficients,
    estimate_to_coefficients,
    group_of,
    sigma_vector,
)
from memscal.compare.readers import (
    read_estimates_csv,
    read_estimates_mcap,
    read_user_estimates,
    write_estimates_mcap,
)
from memscal.compare.run import Comparison, run_comparison
from memscal.compare.stats import compare_estimates, difference_in_sigmas
from memscal.compare.text import display_name, document_text, format_table, save_document
from memscal.jsonfile import to_json_types

__all__ = ["COEFFICIENT_NAMES", "ESTIMATES_JSON_SCHEMA", "ESTIMATE_COLUMNS", "GROUPS",
           "ONBOARD_TOPIC", "PAIRS", "SCHEMA_NAME", "SCHEMA_VERSION", "Comparison", "Estimate",
           "EstimateHistory", "EstimatesError", "coefficient_vector", "compare_estimates",
           "difference_in_sigmas", "display_name", "document_text", "estimate_from_coefficients",
           "estimate_to_coefficients", "format_table", "group_of", "read_estimates_csv",
           "read_estimates_mcap", "read_user_estimates", "run_comparison", "save_document",
           "sigma_vector", "to_json_types", "write_estimates_mcap"]
