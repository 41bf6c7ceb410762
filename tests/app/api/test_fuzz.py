"""Property-based fuzzing of the OpenAPI document with schemathesis (in process, ASGI).

Every operation gets a bounded number of generated requests, authenticated as admin, and the
response must pass schemathesis' checks: no 5xx, and status, headers and body conform to the
document. Excluded checks, each for a stated reason:

- ``status_code_conformance``: the document lists only 200/201/204 and 422, the API also
  answers 401, 403, 404, 409 and 413 by design; ``test_openapi.py`` asks for them to be documented.
- ``positive_data_acceptance``: schema-valid bodies are validated again by the core against the
  robot (joint limits, number of joints, region parameters of the kind), so a 422 is expected.
- ``unsupported_method`` / ``allow_header_conformance``: the frontend mounted at ``/`` answers any
  other method with 405 ``Allow: GET, HEAD``; ``test_openapi.py`` has that as its own test.

The schema is read from ``create_app(...).openapi()`` at import (no lifespan, no I/O); the app
under test is started by schemathesis' ASGI transport on its first request (a lifespan of its
own) and stopped at the end of the module.
"""

from __future__ import annotations

import os

import pytest
import schemathesis
from hypothesis import HealthCheck, Phase, settings
from schemathesis.specs.openapi.checks import (
    allow_header_conformance,
    positive_data_acceptance,
    status_code_conformance,
    unsupported_method,
)

from app.auth import create_token
from app.db import open_database
from app.main import create_app
from app.settings import Settings

# Requests per operation: 5 in the suite (60 operations, ~0.1 s a request with the simulator
# running: the module is a fifth of the suite's time at 8), many more under ``make explore``.
EXAMPLES = 40 if os.environ.get("HYBRIDCAL_HYPOTHESIS_PROFILE") == "explore" else 5
EXCLUDED = [status_code_conformance, positive_data_acceptance, unsupported_method, allow_header_conformance]

schema = schemathesis.openapi.from_dict(
    create_app(Settings(sim=True, viewer_port=0)).openapi(), config=schemathesis.Config(seed=20240601)
)
# Other methods on each path only exercise the 405 of the frontend mount (see above): not sent.
schema.config.phases.coverage.unexpected_methods = set()


@pytest.fixture(scope="module")
def fuzzed(tmp_path_factory):
    """The app under fuzzing and an admin's header. Its lifespan is schemathesis'."""
    from schemathesis.python import asgi

    s = Settings(data_dir=tmp_path_factory.mktemp("fuzz"), sim=True, viewer_port=0)
    app = create_app(s)
    db = open_database(s.url)
    token = create_token(db, "admin", "fuzz")
    db.close()
    yield app, {"Authorization": f"Bearer {token}"}
    asgi.shutdown_lifespans()


@schema.parametrize()
@settings(
    max_examples=EXAMPLES,
    deadline=None,
    database=None,
    phases=[Phase.explicit, Phase.generate],  # no shrinking: a failure is reported as found, with its curl
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much, HealthCheck.data_too_large],
)
def test_fuzz_operation(case, fuzzed):
    app, auth = fuzzed
    response = case.call_and_validate(app=app, headers=auth, excluded_checks=EXCLUDED)
    assert response.status_code < 500
