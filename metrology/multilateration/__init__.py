"""Multilateration networks (laser tracking interferometers): PDOP, self-calibration,
trilateration and layout planning.  Lengths in mm; see :mod:`.model` for conventions.
"""

from metrology.multilateration.calibration import MultilaterationCalibration
from metrology.multilateration.dop import (
    AxisZone,
    PdopGrid,
    Zone,
    optimal_zone,
    optimal_zone_on_axis,
    pdop,
    pdop_grid,
)
from metrology.multilateration.measurement import (
    POINT_STATUS,
    TrilaterationResult,
    trilaterate,
)
from metrology.multilateration.planning import (
    LayoutComparison,
    PlanningResult,
    compare_layouts,
    plan_layout,
)
from metrology.multilateration.selfcal import SelfCalOptions, SelfCalResult, self_calibrate

__all__ = [
    "POINT_STATUS",
    "AxisZone",
    "LayoutComparison",
    "MultilaterationCalibration",
    "PdopGrid",
    "PlanningResult",
    "SelfCalOptions",
    "SelfCalResult",
    "TrilaterationResult",
    "Zone",
    "compare_layouts",
    "optimal_zone",
    "optimal_zone_on_axis",
    "pdop",
    "pdop_grid",
    "plan_layout",
    "self_calibrate",
    "trilaterate",
]
