"""Job kinds: one module per kind (runner, QA checks, figure selection), one table.

* :mod:`.base` — :class:`JobContext`, :class:`Outcome`, :class:`JobKind`.
* :mod:`.registry` — :data:`KINDS` and :func:`get_kind`; callers dispatch through it.
* :mod:`.multilateration_selfcal`, :mod:`.multilateration_measure`,
  :mod:`.multilateration_plan`, :mod:`.wmps_orientation`, :mod:`.wmps_measure`,
  :mod:`.wmps_import` — the kinds; :mod:`.wmps_common` — what the wMPS kinds share.

Import the table from :mod:`service.kinds.registry` (this package itself imports nothing,
so the report modules the kinds build on can import :mod:`.base` freely).
"""
