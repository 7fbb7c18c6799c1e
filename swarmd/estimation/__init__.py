"""Relative localization: the fusion estimator (eq. J), its initialization and the UWB filter.

from swarmd.estimation import RelativeEstimator, EstimatorInput
est = RelativeEstimator(self_index=i, n_drones=N)   # optional config=EstimatorConfig(...)
x0 = est.initialize(window)   # list[EstimatorInput] while static -> (N, 3)
x = est.update(inp)           # (N, 3): row j = x_ij in i's local NED frame, row i = 0, NaN unknown
"""

# swarmd.estimation.config imports swarmd.config.base, whose package imports the schema, which
# imports swarmd.estimation.config: load the config package first so either import order works.
import swarmd.config  # noqa: F401
from swarmd.estimation.config import EstimatorConfig, RangeFilterConfig
from swarmd.estimation.estimator import NeighbourQuality, NotInitializedError, RelativeEstimator
from swarmd.estimation.inputs import EstimatorInput
from swarmd.estimation.range_filter import RangeFilter, RangeFilterOutput
from swarmd.estimation.residuals import prepare

__all__ = [
    "EstimatorConfig",
    "EstimatorInput",
    "NeighbourQuality",
    "NotInitializedError",
    "RangeFilter",
    "RangeFilterConfig",
    "RangeFilterOutput",
    "RelativeEstimator",
    "prepare",
]
