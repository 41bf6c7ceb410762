"""The OpenAPI document (``/openapi.json``, contract §6) describes what the API answers.

What schemathesis' excluded checks (``test_fuzz.py``) would have found, as focused tests: the
documented statuses, the 422 body shape, and the ``Allow`` header of a 405.
"""

from __future__ import annotations

import jsonschema
import numpy as np
import pytest

from app.supervisor import Mode

from .service_support import API


@pytest.fixture(scope="module")
def doc(service) -> dict:
    r = service.client.get("/openapi.json")
    assert r.status_code == 200
    return r.json()


def test_the_document_lists_every_endpoint_of_the_contract(doc):
    ops = {(m.upper(), p.removeprefix(API)) for p, item in doc["paths"].items() for m in item}
    contract = {
        ("GET", "/health"),
        ("POST", "/calibrations"),
        ("GET", "/calibrations/{sid}"),
        ("POST", "/calibrations/{sid}/poses"),
        ("POST", "/calibrations/{sid}/solve"),
        ("POST", "/calibrations/{sid}/activate"),
        ("GET", "/mode"),
        ("POST", "/mode"),
        ("POST", "/mode/estop"),
        ("POST", "/mode/takeover"),
        ("POST", "/mode/reset"),
    }
    assert contract <= ops, contract - ops


def _validator(doc: dict, ref: str):
    schema = {"$ref": ref, "components": doc["components"]}
    return jsonschema.Draft202012Validator(schema)


def test_every_422_body_has_the_documented_shape(service, doc):
    """Each operation documents the shape of its 422; pydantic's errors and the core's errors
    (and handler-raised 422s) must all answer that documented shape."""
    ref = doc["paths"][API + "/calibrations"]["post"]["responses"]["422"]["content"]["application/json"]["schema"][
        "$ref"
    ]
    validator = _validator(doc, ref)
    skew = np.eye(4)
    skew[0, 1] = 0.5
    samples = {
        "schema error": service.post("/calibrations", json={"robot": 3}),
        "core error": service.post(
            "/calibrations", json={"nominal": {"T_a": skew.tolist(), "T_b": np.eye(4).tolist()}}
        ),
    }
    for what, r in samples.items():
        assert r.status_code == 422
        errors = [e.message for e in validator.iter_errors(r.json())]
        assert not errors, f"{what}: {r.json()} does not match {ref}: {errors}"


def test_the_statuses_answered_by_design_are_documented(doc):
    """401 and 403 on every authenticated operation, 404 where a path names an id, 409 on the
    mode requests (docs/service.md, "Errors")."""
    missing = []
    for path, item in doc["paths"].items():
        for method, op in item.items():
            codes = set(op["responses"])
            want = set()
            if path != API + "/health":
                want |= {"401", "403"}
            if "{" in path:
                want.add("404")
            if path in (API + "/mode", API + "/mode/reset", API + "/mode/takeover") and method == "post":
                want.add("409")
            if want - codes:
                missing.append(f"{method.upper()} {path}: {sorted(want - codes)}")
    assert not missing, "undocumented statuses:\n" + "\n".join(missing)


def test_405_names_the_methods_the_path_has(service):
    """A method the path does not have is 405 with ``Allow`` listing the ones it has (RFC 9110 §15.5.6)."""
    r = service.client.put(API + "/mode", headers=service.auth("admin"))
    assert r.status_code == 405
    allowed = {m.strip() for m in r.headers["allow"].split(",")}
    assert {"GET", "POST"} <= allowed, f"Allow: {r.headers['allow']}"
    assert service.mode() == Mode.STANDBY.value
