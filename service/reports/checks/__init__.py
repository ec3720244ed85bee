"""Pure QA logic: engine result + tolerances -> the JSON report (no I/O, no plotting).

Every function here takes plain dicts (the engines' ``to_dict()`` output as the runners store
it) and returns JSON-able dicts that validate against :class:`schemas.reports.Report`.
Lengths are mm, angles rad, PDOP / geometry figures dimensionless.

A check that cannot be evaluated (the result lacks the data, or the check does not apply to
the job kind) is reported with status ``not_applicable`` and the reason; it is never dropped.

Modules, by concern:

* :mod:`.common` — check records, the verdict, tolerances, number helpers, constants.
* :mod:`.geometry` — PDOP and the geometry check.
* :mod:`.adjustment` — checks of a least-squares adjustment (global test, residuals, ...).
* :mod:`.measurements` — checks shared by point measurements of either system.
* :mod:`.tables` — station / parameter / transmitter tables.
* :mod:`.jobs` — :func:`build_job_report` (dispatch through the table of job kinds,
  result normalisation).
* :mod:`.versions` — :func:`build_version_report` (calibration versions, drift).

The checks of each job kind (self-calibration, measurement, planning, wMPS orientation,
measurement, import) live with the kind in :mod:`service.kinds`, built from these blocks.

This package re-exports the names other code imports from ``service.reports.checks``.
"""

from service.reports.checks.adjustment import (
    convergence_check,
    describe_rejection,
    global_test_check,
    reference_check,
)
from service.reports.checks.common import (
    CHECK_ORDER,
    MAX_TABLE_ROWS,
    TITLES,
    arr,
    check,
    compare,
    correlation,
    fmt,
    jsonable,
    not_applicable,
    num,
    resolve_tolerances,
    sigmas_from,
    station_index,
)
from service.reports.checks.geometry import pdop_values
from service.reports.checks.jobs import build_job_report, iter_figures, normalise
from service.reports.checks.measurements import status_labels
from service.reports.checks.tables import transmitter_centre_cov
from service.reports.checks.versions import build_version_report, version_stations

__all__ = [
    "CHECK_ORDER",
    "MAX_TABLE_ROWS",
    "TITLES",
    "arr",
    "build_job_report",
    "build_version_report",
    "check",
    "compare",
    "convergence_check",
    "correlation",
    "describe_rejection",
    "fmt",
    "global_test_check",
    "iter_figures",
    "jsonable",
    "normalise",
    "not_applicable",
    "num",
    "pdop_values",
    "reference_check",
    "resolve_tolerances",
    "sigmas_from",
    "station_index",
    "status_labels",
    "transmitter_centre_cov",
    "version_stations",
]
