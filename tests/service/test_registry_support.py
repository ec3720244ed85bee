"""Helpers of the registry / audit tests (no tests here): simulated calibration versions."""

from __future__ import annotations

import uuid

import numpy as np

from schemas.networks import NetworkCreate
from service.db.engine import unit_of_work
from service.registry.versions import NewCalibration, create_version
from service.usecases.networks import create_network
from tests.support.sessions import NOMINAL_STATIONS, relative_lengths, selfcal_truth

NAMES_321 = ["x2", "x3", "y3", "x4", "y4", "z4", "x0", "y0", "z0"]
HOME = np.array([1500.0, 1500.0, 2000.0])
IDS = ["B1", "B2", "B3", "B4"]


def make_network(network_id: str = "cell-1", kind: str = "multilateration") -> str:
    with unit_of_work() as db:
        create_network(db, NetworkCreate(id=network_id, name=network_id, kind=kind), "setup")
    return network_id


def plausible_covariance(rng: np.random.Generator, p: int = 9, sigma: float = 0.01
                         ) -> np.ndarray:
    """An SPD covariance with correlations, standard deviations around ``sigma`` (mm)."""
    J = rng.normal(size=(4 * p, p))
    C = np.linalg.inv(J.T @ J) * 4 * p * sigma**2
    return (C + C.T) / 2


def _vector(stations: np.ndarray, home: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    q = np.concatenate([np.asarray(stations, float).ravel(), home])
    # column of each name in q = [B1, B2, B3, B4, P0]
    cols = [(12 if int(n[1:]) == 0 else 3 * (int(n[1:]) - 1)) + "xyz".index(n[0])
            for n in NAMES_321]
    return q, np.array(cols)


def calibration_from(stations: np.ndarray, cov: np.ndarray, *, home: np.ndarray = HOME,
                     vf: float = 1.0) -> NewCalibration:
    """A multilateration version of ``stations`` (3-2-1 datum), laid out like the engine's."""
    st = np.asarray(stations, float)
    params = {"stations": st.tolist(), "home": list(map(float, home)),
              "dead_paths": np.linalg.norm(home - st, axis=1).tolist(),
              "parameter_names": NAMES_321, "station_ids": IDS,
              "datum": {"type": "321", "fixed": ["x1", "y1", "z1", "y2", "z2", "z3"]},
              "variance_factor": vf, "dof": 31}
    return NewCalibration(kind="multilateration.selfcal", parameters=params,
                          parameter_names=NAMES_321, covariance=cov, datum=params["datum"],
                          variance_factor=vf, dof=31, residual_stats={"n_observations": 40},
                          solver={"name": "simulated"})


def noisy(truth: np.ndarray, cov: np.ndarray, rng: np.random.Generator,
          home: np.ndarray = HOME) -> tuple[np.ndarray, np.ndarray]:
    """Estimated (stations, home): truth plus one draw of N(0, cov) on the named parameters."""
    q, cols = _vector(truth, home)
    q = q.copy()
    q[cols] += np.linalg.cholesky(cov) @ rng.normal(size=len(cols))
    return q[:12].reshape(4, 3), q[12:]


def job_qa(status: str = "pass") -> dict:
    """A producing job's QA as a version records it: one global-test check that passes,
    and (``status="fail"``) a parameter-sigma check that fails."""
    from schemas.networks import Tolerances
    from service.reports.checks.common import check, verdict

    checks = [check("global_test", "pass", value=1.0, comparison="within", lower=0.6,
                    upper=1.5)]
    if status == "fail":
        checks.append(check("parameter_sigmas", "fail", value=0.2, unit="mm", comparison="<=",
                            threshold=0.05, reason="largest station sigma 0.2 mm exceeds "
                            "the threshold 0.05 mm"))
    return {"schema_version": "1.0", "verdict": verdict(checks), "checks": checks,
            "tolerances": Tolerances().model_dump()}


def add_version(network_id: str, calib: NewCalibration, actor: str = "alice",
                qa: dict | str | None = "pass") -> int:
    """Store ``calib`` as the next version (its own transaction); its number. ``qa``: the
    job QA recorded with it ("pass" / "fail" for :func:`job_qa`, None: not recorded)."""
    with unit_of_work() as db:
        return create_version(db, network_id=network_id, job_id=uuid.uuid4().hex, calib=calib,
                              inputs=[{"session_id": uuid.uuid4().hex,
                                       "sha256": uuid.uuid4().hex * 2}], actor=actor,
                              qa=job_qa(qa) if isinstance(qa, str) else qa).number


def selfcal(rng: np.random.Generator, stations=NOMINAL_STATIONS, m: int = 30,
            sigma: float = 0.001) -> NewCalibration:
    """A real self-calibration of a simulated session of ``stations`` (engine's output)."""
    from metrology.multilateration import self_calibrate

    st, home, targets = selfcal_truth(rng, m=m, stations=stations)
    lengths = relative_lengths(st, home, targets, sigma, rng)
    res = self_calibrate(lengths, sigma, nominal=np.asarray(NOMINAL_STATIONS))
    assert res.converged, res.message
    calib = res.calibration.to_dict()
    cov = np.asarray(calib.pop("covariance"), float)
    calib["station_ids"] = IDS
    return NewCalibration(kind="multilateration.selfcal", parameters=calib,
                          parameter_names=calib["parameter_names"], covariance=cov,
                          datum=calib["datum"], variance_factor=calib["variance_factor"],
                          dof=calib["dof"], solver={"name": "self_calibrate"})
