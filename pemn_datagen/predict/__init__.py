"""A motion-forecasting benchmark on a dataset's shards: the task (:mod:`.task`), the
Argoverse 2 metrics with intervals clustered by episode (:mod:`.metrics`), reference
forecasters (:mod:`.models`) and the run that trains and scores them (:mod:`.bench`)."""

from .bench import PredictError, benchmark, write_table
from .metrics import MISS_M, clustered_mean, forecast_metrics
from .models import MODELS
from .task import Task

__all__ = ["MISS_M", "MODELS", "PredictError", "Task", "benchmark", "clustered_mean",
           "forecast_metrics", "write_table"]  # fmt: skip
