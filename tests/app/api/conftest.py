"""Fixtures of the in-process API tests (helpers in ``service_support``).

``service`` is one running service shared by the tests of a module (they leave it in ``standby``,
without regions); ``fresh_service`` is a new one for a test whose state matters.
"""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from .service_support import Service, running_service


@pytest.fixture(scope="module")
def service(tmp_path_factory) -> Iterator[Service]:
    """One running service for the tests of a module; they must leave it in standby without regions."""
    with running_service(tmp_path_factory.mktemp("service")) as svc:
        yield svc


@pytest.fixture
def fresh_service(tmp_path) -> Iterator[Service]:
    """A new running service for one test."""
    with running_service(tmp_path) as svc:
        yield svc


@pytest.fixture
def restore(service) -> Iterator[None]:
    """Put the module's service back in standby without regions after the test, pass or fail, so
    that one failure does not cascade into the next tests of the module."""
    yield
    service.restore()
