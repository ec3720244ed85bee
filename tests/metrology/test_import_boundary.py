"""The numerical core imports nothing but numpy, scipy and the standard library."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

CORE = Path(__file__).resolve().parents[2] / "metrology"
ALLOWED = {"numpy", "scipy", "metrology"}


def test_core_sources_import_only_numpy_scipy_stdlib():
    bad = []
    for path in CORE.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            for name in names:
                top = name.split(".")[0]
                if top not in ALLOWED and top not in sys.stdlib_module_names:
                    bad.append(f"{path.relative_to(CORE.parent)}: {name}")
    assert not bad, "forbidden imports in the numerical core:\n" + "\n".join(bad)


def test_importing_the_core_loads_no_web_db_or_queue_code():
    code = ("import sys, metrology, metrology.multilateration, metrology.wmps; "
            "bad = [m for m in sys.modules if m.split('.')[0] in "
            "{'fastapi','sqlalchemy','celery','pydantic','service','workers','redis'}]; "
            "print(bad); sys.exit(1 if bad else 0)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       cwd=CORE.parent)
    assert r.returncode == 0, r.stdout + r.stderr
