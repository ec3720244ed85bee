"""Pure numerical core of lvmcal: numpy + scipy only.

Nothing in this package may import web, database or queue code (enforced by
``tests/metrology/test_import_boundary.py``). Lengths are in mm, angles in rad.
"""

__version__ = "0.1.0"
