"""Version numbering under concurrency, the unique backstop, compact deferred covariance."""

from __future__ import annotations

import threading
import uuid

import numpy as np
import pytest
from sqlalchemy import func, inspect, select, update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

import service.db.engine as engine_mod
from service.audit import verify_chain
from service.db.engine import unit_of_work
from service.db.models import AuditEvent, CalibrationVersion, Network
from service.registry.versions import (
    create_version,
    get_version,
    load_covariance,
    state_hash,
    verify_content,
)
from tests.service.test_registry_support import (
    NOMINAL_STATIONS,
    add_version,
    calibration_from,
    make_network,
    plausible_covariance,
)

N_THREADS = 20


@pytest.fixture
def wide_pool(env, monkeypatch):
    """Engines with room for every thread at once (the default pool holds 15)."""
    real = engine_mod.create_engine

    def create(url, **kw):
        kw.update(pool_size=N_THREADS + 5, max_overflow=0)
        return real(url, **kw)

    monkeypatch.setattr(engine_mod, "create_engine", create)
    engine_mod.reset_engine()
    yield
    engine_mod.reset_engine()


def test_twenty_simultaneous_calibrations_are_numbered_1_to_20(wide_pool):
    net = make_network()
    calib = calibration_from(NOMINAL_STATIONS, plausible_covariance(np.random.default_rng(0)))
    barrier = threading.Barrier(N_THREADS)
    numbers: list[int] = []
    errors: list[BaseException] = []
    lock = threading.Lock()

    def finish_calibration() -> None:
        try:
            with unit_of_work() as db:
                barrier.wait(timeout=30)  # all 20 transactions open, then all insert at once
                v = create_version(db, network_id=net, job_id=uuid.uuid4().hex, calib=calib,
                                   inputs=[], actor="worker")
                number = v.number
            with lock:
                numbers.append(number)
        except BaseException as exc:
            with lock:
                errors.append(exc)

    threads = [threading.Thread(target=finish_calibration) for _ in range(N_THREADS)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=60)
    assert not errors, errors
    assert sorted(numbers) == list(range(1, N_THREADS + 1))  # no gaps, no duplicates
    with unit_of_work() as db:
        stored = db.scalars(select(CalibrationVersion.number).where(
            CalibrationVersion.network_id == net).order_by(CalibrationVersion.number)).all()
        assert stored == list(range(1, N_THREADS + 1))
        assert db.get(Network, net).last_version == N_THREADS
        created = db.scalars(select(AuditEvent).where(AuditEvent.action == "version.created")
                             .order_by(AuditEvent.seq)).all()
        assert [e.details["number"] for e in created] == list(range(1, N_THREADS + 1))
        assert verify_chain(db).valid


def test_unique_key_is_the_backstop(env):
    net = make_network()
    add_version(net, calibration_from(NOMINAL_STATIONS, np.eye(9) * 1e-4))
    with pytest.raises(IntegrityError), unit_of_work() as db:
        v = get_version(db, net, 1)
        db.add(CalibrationVersion(
            network_id=net, number=1, status="candidate", kind=v.kind, parameters={},
            parameter_names=[], datum={}, residual_stats={}, covariance=b"",
            covariance_shape=[0, 0], covariance_sha256="0" * 64, inputs=[], solver={},
            content_sha256="0" * 64, created_by="x"))
        db.flush()


def test_version_holds_everything_and_covariance_is_deferred(env):
    net = make_network()
    cov = plausible_covariance(np.random.default_rng(1))
    number = add_version(net, calibration_from(NOMINAL_STATIONS, cov, vf=1.07))
    with unit_of_work() as db:
        v = get_version(db, net, number)
        assert "covariance" not in inspect(v).dict  # not loaded until asked
        assert v.covariance_shape == [9, 9] and v.covariance_dtype == "<f8"
        assert v.variance_factor == 1.07 and v.dof == 31 and v.created_by == "alice"
        assert v.solver["software"] == "lvmcal" and v.solver["name"] == "simulated"
        assert v.inputs[0]["sha256"]
        np.testing.assert_array_equal(load_covariance(v), cov)  # bit for bit
        assert len(v.covariance) == 9 * 9 * 8  # compact: raw float64
        assert verify_content(v) == []
        assert state_hash(v) != state_hash(v, "approved")


def test_tampered_content_or_covariance_is_detected(env):
    net = make_network()
    add_version(net, calibration_from(NOMINAL_STATIONS, np.eye(9) * 1e-4))
    with unit_of_work() as db:
        v = get_version(db, net, 1, covariance=True)
        Session.expunge(db, v)
    v.parameters = {**v.parameters, "stations": [[0, 0, 0]] * 4}
    assert verify_content(v) == ["stored content does not match content_sha256"]
    v.covariance = b"\x00" * len(v.covariance)
    assert "stored covariance does not match covariance_sha256" in verify_content(v)


def test_database_refuses_changing_or_deleting_a_version(env):
    net = make_network()
    add_version(net, calibration_from(NOMINAL_STATIONS, np.eye(9) * 1e-4))
    attempts = [
        update(CalibrationVersion).values(variance_factor=0.5),
        update(CalibrationVersion).values(covariance=b"\x00" * 648),
        update(CalibrationVersion).values(status="active"),  # unapproved -> active
        update(CalibrationVersion).values(status="approved", reviewed_by="alice"),  # self
        CalibrationVersion.__table__.delete(),
    ]
    for stmt in attempts:
        with pytest.raises(Exception) as info, unit_of_work() as db:
            db.execute(stmt)
        assert any(w in str(info.value) for w in ("immutable", "permanent", "approval",
                                                  "transition")), info.value
    with unit_of_work() as db:
        assert db.scalar(select(func.count()).select_from(CalibrationVersion)) == 1
        assert get_version(db, net, 1).status == "candidate"


def test_content_with_negative_zero_and_huge_floats_verifies_on_every_backend(env):
    """PostgreSQL's JSONB reads -0.0 back as 0.0 and 1.5e+300 as an int; the version's
    content hash must still verify after that round trip (it did not: an auditor's
    'verify versions' reported untouched versions as altered on PostgreSQL)."""
    net = make_network()
    calib = calibration_from(NOMINAL_STATIONS, np.eye(9) * 1e-4)
    calib.parameters["stations"][0] = [-0.0, 0.0, -0.0]
    calib.parameters["extra"] = {"huge": 1.5e300, "tiny": -0.0, "big": 1e16, "n": 3}
    calib.residual_stats["max_abs"] = -0.0
    number = add_version(net, calib)
    with unit_of_work() as db:
        v = get_version(db, net, number, covariance=True)
        assert verify_content(v) == []
        assert v.parameters["extra"]["n"] == 3
        assert float(v.parameters["extra"]["huge"]) == 1.5e300
