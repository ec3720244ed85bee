"""QA reports of jobs and calibration versions: JSON (published schema
:class:`schemas.reports.Report`), self-contained HTML with inline SVG plots, and PDF.

* :func:`render_job_report` ``(ctx, outcome) -> (report, artifacts)`` — called in the worker
  by :func:`service.usecases.compute.compute_job`.
* :func:`render_version_report` ``(version, history=None, ...) -> (report, artifacts)`` — for
  the worker to call when a calibration version is created.

``artifacts`` is a list of ``(name, media_type, bytes)``: ``report.html``, ``report.pdf``
(unless ``settings.reports_pdf`` is false) and, for versions, ``report.json``.
"""

from service.reports.render import render_job_report, render_version_report

__all__ = ["render_job_report", "render_version_report"]
