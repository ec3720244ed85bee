"""What the wMPS kinds share: the one registry hand-over of a wMPS calibration.

Every calibration version of a wMPS network -- computed by ``wmps.orientation`` or
registered by ``wmps.import`` -- leaves as one :class:`NewCalibration` built by
:func:`new_calibration`, so both go through the same registry path and review.
"""

from __future__ import annotations

import numpy as np

from metrology import wmps
from service.registry.versions import NewCalibration


def new_calibration(kind: str, calib: wmps.WmpsCalibration, *, residual_stats: dict,
                     solver: dict) -> NewCalibration:
    """The one registry hand-over of a wMPS calibration (orientation or import)."""
    params = calib.to_dict()
    covariance = np.asarray(params.pop("covariance"), float)
    vf = params.get("variance_factor")
    return NewCalibration(
        kind=kind, parameters=params, parameter_names=params["parameter_names"],
        covariance=covariance, datum={"type": params.get("datum_type"),
                                      "description": params.get("datum")},
        variance_factor=vf, dof=params.get("dof"), residual_stats=residual_stats,
        solver=solver)
