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


def test_every_answer_has_a_typed_schema(doc):
    """Every operation's success answer is a named model (or a typed list of them) in OpenAPI, so
    clients see its shape; only 204s, the JPEG preview and the simulated patient's STL have no JSON body."""
    untyped = []
    for path, item in doc["paths"].items():
        for method, op in item.items():
            ok = {c: r for c, r in op["responses"].items() if c.startswith("2")}
            for code, r in ok.items():
                content = r.get("content", {})
                if code == "204" or {"image/jpeg", "model/stl"} & set(content):
                    continue
                schema = content.get("application/json", {}).get("schema", {})
                extra = schema.get("additionalProperties")
                typed_map = schema.get("type") == "object" and isinstance(extra, dict) and "type" in extra
                named = "$ref" in schema or "$ref" in schema.get("items", {}) or typed_map
                if not named:
                    untyped.append(f"{method.upper()} {path} {code}: {schema}")
    assert not untyped, "answers without a typed model:\n" + "\n".join(untyped)


def test_every_error_class_has_one_status_and_code():
    """The one table (app/errors.py): every error class the service raises is in it, every code
    is distinct, and a class not in the table answers as its nearest listed ancestor."""
    from app import errors
    from calib_core.errors import HybridCalError
    from calib_core.vision.measure import MeasurementError

    service_errors = {c for c in vars(errors).values() if isinstance(c, type) and issubclass(c, errors.ServiceError)}
    assert service_errors - {errors.ServiceError} <= set(errors.ERROR_TABLE)
    codes = [code for _, code in errors.ERROR_TABLE.values()]
    assert len(codes) == len(set(codes)), codes
    assert all(400 <= status < 500 for status, _ in errors.ERROR_TABLE.values())
    assert errors.http_error(MeasurementError("x", "not_found")) == (422, "invalid_input")  # an InputError
    assert errors.http_error(HybridCalError("x")) == (422, "calibration_error")
    assert errors.http_error(ValueError("a bug")) is None  # not ours: a 500, never a silent 4xx
