"""wMPS / iGPS (rotating laser planes) numerical engine.

Model and conventions: :mod:`metrology.wmps.model` (DESIGN.md section 2, the paper's eq. (1):
``p = R X + T`` global -> transmitter, plane ``[a b c] R_z(theta) p + d = 0``). Lengths mm,
angles rad.
"""

from metrology.wmps.calibration import PARAMETERISATION, WmpsCalibration, pose_parameter_names
from metrology.wmps.model import (
    Transmitter,
    fan_plane,
    forward,
    rotation_from_angles,
    rotation_from_vector,
    rotation_to_angles,
    rotation_to_vector,
    wrap_2pi,
    wrap_pi,
)
from metrology.wmps.orientation import (
    ControlPoints,
    OrientationResult,
    ScaleBars,
    calibrate_orientation,
)
from metrology.wmps.positioning import METHODS, STATUSES, PositionResult, position
from metrology.wmps.weights import ReferenceField, reference_sigma

__all__ = [
    "METHODS",
    "PARAMETERISATION",
    "STATUSES",
    "ControlPoints",
    "OrientationResult",
    "PositionResult",
    "ReferenceField",
    "ScaleBars",
    "Transmitter",
    "WmpsCalibration",
    "calibrate_orientation",
    "fan_plane",
    "forward",
    "pose_parameter_names",
    "position",
    "reference_sigma",
    "rotation_from_angles",
    "rotation_from_vector",
    "rotation_to_angles",
    "rotation_to_vector",
    "wrap_2pi",
    "wrap_pi",
]
