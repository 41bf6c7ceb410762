"""The service's persistence on PostgreSQL: the API tests that store something (sessions, poses,
results and the calibration in force, regions, bone models, registrations and their decisions,
the audit log, tokens), run again on a service whose database is a fresh PostgreSQL database
(tests/db_backends.py), and the restart that restores what is in force.

The tests themselves are the SQLite suite's (imported below: pytest runs them here again, with
this module's ``service``); their SQLite runs are in their own modules. Skipped without
``HYBRIDCAL_TEST_POSTGRES_URL`` (``make test-postgres``), failed instead under
``HYBRIDCAL_REQUIRE_POSTGRES=1`` (CI).
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest

from app.auth import create_token
from app.db import open_database
from tests.db_backends import postgres_database

from .service_support import Service, running_service, simulated_poses
from .test_endpoints import (  # noqa: F401  (collected here again, on PostgreSQL)
    test_audit_verifies_pages_and_records_the_actor,
    test_calibration_session_lifecycle,
    test_regions_crud_changes_the_tools_nearest_region_and_distance,
    test_the_calibration_in_force_has_the_id_activate_answered,
    test_the_stored_result_keeps_its_result_id,
    test_timestamps_carry_a_time_zone_and_agree_between_create_and_get,
)
from .test_errors import (  # noqa: F401
    sid,
    test_404_for_an_unknown_pose_index,
    test_404_for_an_unknown_region,
    test_404_for_an_unknown_session,
    test_a_nul_character_in_a_name_or_an_id_is_a_4xx_not_a_500,
    test_ids_beyond_32_bits_are_a_404_not_a_500,
    test_ids_beyond_64_bits_are_a_4xx_not_a_500,
)
from .test_flange_poses import (  # noqa: F401
    test_a_session_cannot_mix_joint_and_flange_poses,
    test_a_session_of_flange_poses_solves_near_the_truth,
)
from .test_registrations import (  # noqa: F401
    calibrated,
    test_a_bone_model_uploads_as_a_file_and_a_bad_file_stores_nothing,
    test_a_model_frame_region_is_placed_by_the_registration_in_force,
    test_accept_reject_supersede_audit_and_roles,
)

pytestmark = pytest.mark.usefixtures("restore")


@pytest.fixture(scope="module")
def pg_url() -> Iterator[str]:
    """A fresh PostgreSQL database for this module (not migrated: the service migrates it)."""
    with postgres_database("service") as url:
        yield url


@pytest.fixture(scope="module")
def service(pg_url, tmp_path_factory) -> Iterator[Service]:
    """The module's running service, on PostgreSQL."""
    with running_service(tmp_path_factory.mktemp("pg-service"), database_url=pg_url) as svc:
        assert svc.app.state.runtime is not None
        yield svc


def test_the_calibration_regions_and_tokens_in_force_survive_a_restart_on_postgresql(tmp_path_factory):
    """A second service over the same PostgreSQL database has the first one's calibration in
    force, its regions, its tokens and its whole audit chain (verified, the restore logged)."""
    with postgres_database("restart") as url:
        with running_service(tmp_path_factory.mktemp("pg-restart-1"), database_url=url) as first:
            first.calibrate()
            r = first.post(
                "/regions", json={"name": "nerve", "kind": "sphere", "params": {"centre": [0, 0, -5000], "radius": 4}}
            )
            assert r.status_code == 201, r.text
            sid = first.new_session(simulated_poses(3))
            in_force = first.get("/robot").json()["calibration_in_force"]
            audit_before = first.get("/audit", params={"limit": 1000}).json()
        db = open_database(url)  # a token made between the two runs, as `hybridcal token create` does
        token = create_token(db, "surgeon", "between")
        db.close()
        with running_service(tmp_path_factory.mktemp("pg-restart-2"), database_url=url) as again:
            cal = again.get("/robot").json()["calibration_in_force"]
            assert cal["result_id"] == in_force["result_id"]
            np.testing.assert_array_equal(cal["T_a"], in_force["T_a"])
            assert [g["name"] for g in again.get("/regions").json()] == ["nerve"]
            assert again.get(f"/calibrations/{sid}").json()["pose_count"] == 3
            me = again.client.get("/api/v1/me", headers={"Authorization": f"Bearer {token}"})
            assert me.status_code == 200 and me.json()["role"] == "surgeon"
            audit = again.get("/audit", params={"limit": 1000}).json()
            assert audit["verification"]["ok"], audit["verification"]
            assert audit["entries"][: audit_before["total"]] == audit_before["entries"]
            assert any(e["actor"] == "system (restored on start)" for e in audit["entries"][audit_before["total"] :])
