"""Static HTML report of a dataset directory (``report/index.html`` plus PNG figures).

Per level: success and collision rate over the personality-pair grid, collision rate against
alpha with 95% Wilson intervals, example trajectories of an aggressive and a conservative
pair, and outcome rates by policy kind and split; plus overall tables across levels.

Everything is read lazily from the Parquet tables (every file stores its level) with only
the needed columns; the steps and maps tables are read for the few example episodes only.
"""

from .render import render_report, report_files, report_main

__all__ = ["render_report", "report_files", "report_main"]
