"""The paper's experiment, simulated: dynamic weighting beats the unweighted solutions."""

from __future__ import annotations

import numpy as np

from metrology.wmps import position
from metrology.wmps.simulate import paper_scenario


def run_paper_trials(n_trials: int = 300, seed: int = 2015) -> dict[str, np.ndarray]:
    """Mean 3D error (mm) per method and region over ``n_trials`` seeded realisations."""
    rng = np.random.default_rng(seed)
    errs: dict[str, list[np.ndarray]] = {"linear": [], "angle": [], "angle-dynamic": []}
    regions = []
    for _ in range(n_trials):
        sc = paper_scenario(rng, n_points=6)
        regions.append(sc.point_region)
        for m in errs:
            kw = {"references": sc.references} if m == "angle-dynamic" else {}
            res = position(sc.transmitters, sc.theta, method=m, **kw)  # type: ignore[arg-type]
            assert np.all(res.ok)
            errs[m].append(np.linalg.norm(res.positions - sc.points, axis=1))
    out = {m: np.concatenate(v) for m, v in errs.items()}
    out["region"] = np.concatenate(regions)
    return out


def test_dynamic_weighting_beats_unweighted() -> None:
    e = run_paper_trials()
    mean = {m: float(np.mean(e[m])) for m in ("linear", "angle", "angle-dynamic")}
    print("\nmean 3D error over 1800 test points (mm):",
          {m: round(v, 4) for m, v in mean.items()})
    for r, name in enumerate("ABC"):
        sel = e["region"] == r
        print(f"  region {name}:", {m: round(float(np.mean(e[m][sel])), 4)
                                    for m in ("linear", "angle", "angle-dynamic")})
    assert 0.05 < mean["angle-dynamic"] < mean["linear"] < 0.35  # paper-sized errors
    assert mean["angle-dynamic"] < 0.85 * mean["angle"]
    assert mean["angle"] <= 1.02 * mean["linear"]
    # not just on average: in every region
    for r in range(3):
        sel = e["region"] == r
        assert np.mean(e["angle-dynamic"][sel]) < np.mean(e["angle"][sel])
