"""Shared fixtures: the shipped robot and the contract's JSON Schemas."""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from importlib import resources

import jsonschema
import pytest
from hypothesis import settings

from calib_core.formats import default_robot, default_robot_description

from .db_backends import BACKENDS, migrated_database

# Property tests: the suite (CI included) draws the same examples on every run, so that a landing
# is never blocked by an example found for code it did not touch; counterexamples found so far are
# kept as explicit ``@example``s beside their tests. Exploring for new ones is a developer habit:
# ``make explore`` (``HYBRIDCAL_HYPOTHESIS_PROFILE=explore``) draws new random examples on every run
# and keeps the failures it finds in ``.hypothesis/``: add them as ``@example``s when fixing them.
settings.register_profile("ci", derandomize=True, database=None, print_blob=True)
settings.register_profile("explore", print_blob=True)
settings.load_profile(os.environ.get("HYBRIDCAL_HYPOTHESIS_PROFILE", "ci"))


@pytest.hookimpl(tryfirst=True)  # before pytest-xdist reads the groups
def pytest_collection_modifyitems(config, items):
    """``make test`` runs the suite on two processes (pytest-xdist, ``--dist loadgroup``): the
    tests of a module stay on one (they share its module-scoped service or scenario), and the
    browser tests all on one (one chromium, one server). A module's PostgreSQL cases (the
    ``backend`` fixture) are a group of their own, so the two backends of one module can run side
    by side."""
    for item in items:
        if item.get_closest_marker("xdist_group") is None:
            module = item.nodeid.split("::")[0]
            group = "browser" if module.startswith("tests/e2e/browser/") else module
            callspec = getattr(item, "callspec", None)
            if callspec is not None and callspec.params.get("backend") == "postgresql":
                group += ":postgresql"  # no brackets: xdist takes a group ending in "]" for a test id
            item.add_marker(pytest.mark.xdist_group(group))


@pytest.fixture(scope="session")
def robot():
    """The shipped SCORBOT-ER 4u + triglide (parsed)."""
    return default_robot()


@pytest.fixture(scope="session")
def raw_robot() -> dict:
    """The shipped robot description as JSON (contract §1)."""
    return default_robot_description()


def _validator(name: str) -> jsonschema.protocols.Validator:
    schema = json.loads(resources.files("calib_core.schemas").joinpath(name).read_text(encoding="utf-8"))
    cls = jsonschema.validators.validator_for(schema)
    cls.check_schema(schema)
    return cls(schema)


@pytest.fixture(scope="session")
def result_validator():
    """Validator of ``calib_core/schemas/result.schema.json`` (contract §3)."""
    return _validator("result.schema.json")


@pytest.fixture(scope="session")
def measurements_validator():
    """Validator of ``calib_core/schemas/measurements.schema.json`` (contract §2)."""
    return _validator("measurements.schema.json")


@pytest.fixture(scope="module", params=BACKENDS)
def backend(request) -> str:
    """The database backend of a module's persistence tests: "sqlite", then "postgresql" (a fresh
    database on ``HYBRIDCAL_TEST_POSTGRES_URL``'s server; skipped without it, failed without it
    under ``HYBRIDCAL_REQUIRE_POSTGRES=1``: tests/db_backends.py)."""
    return request.param


@pytest.fixture(scope="module")
def db_url(backend, tmp_path_factory) -> Iterator[str]:
    """A database of ``backend`` for the tests of a module, migrated as the service does on start."""
    with migrated_database(backend, tmp_path_factory.mktemp(f"db-{backend}"), "module") as url:
        yield url
