"""Evaluation of trained IGG models: geodesic error (stage 1), generation against the real follow-up (stage 2),
dose-response with the counterfactual ground truth of simulated cohorts, and the report.

- :func:`evaluate_igg`: the bundles' ``evaluate`` run id, all of the below into ``report.json`` / ``report.md``;
- :func:`evaluate_geodesic`, :func:`evaluate_generation`, :func:`evaluate_dose_response`: the evaluators;
- :func:`write_report`, :func:`report_summary`, :func:`print_report_summary`: the report;
- :func:`run_table1`, :func:`write_table1`: the paper's Table 1, IGG against the image-space VDM
  (``python -m monai_igg.evaluation table1``).
"""

from . import dose, evaluate, generation, geodesic, report, table1
from .dose import *  # noqa: F401,F403
from .evaluate import *  # noqa: F401,F403
from .generation import *  # noqa: F401,F403
from .geodesic import *  # noqa: F401,F403
from .report import *  # noqa: F401,F403
from .table1 import *  # noqa: F401,F403

__all__ = [*dose.__all__, *evaluate.__all__, *generation.__all__, *geodesic.__all__, *report.__all__,
           *table1.__all__]
