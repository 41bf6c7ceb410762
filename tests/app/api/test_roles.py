"""The role matrix (contract §6, ``app.auth.PERMISSIONS``) and authentication.

Every mutating endpoint is mapped to the action it must check (``MUTATIONS``); the expected
answer for every role comes from ``PERMISSIONS`` itself: the success status when the role may,
403 naming the action and the roles that may otherwise. Two actions have the same roles
(``mode`` and ``takeover``; ``read`` and ``estop``), so a further test empties one action's
roles (a change to the table, not a mock) and requires that exactly that action's endpoints refuse.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass

import pytest

from app.auth import PERMISSIONS, ROLES

from .service_support import API, Service, simulated_poses

EMPTY_SESSION = "00000000-0000-0000-0000-000000000000"


@dataclass(frozen=True)
class Mutation:
    """One mutating endpoint: the action it must check, how to call it, what success looks like.

    ``setup(svc)`` prepares what the call needs (as admin) and returns the path; ``body`` is its
    JSON; ``cleanup(svc)`` brings the service back to standby without regions afterwards."""

    action: str
    method: str
    success: int
    setup: Callable[[Service], str]
    body: dict | None = None
    cleanup: Callable[[Service], None] = lambda svc: None
    content: bytes | None = None  # a raw body (a file upload) instead of JSON

    def send(self, svc: Service, path: str, headers: dict):
        if self.content is not None:
            return svc.client.request(self.method, API + path, headers=headers, content=self.content)
        return svc.client.request(self.method, API + path, headers=headers, json=self.body)


def _pose_in_scratch(svc: Service) -> str:
    sid = svc.state["scratch"]
    r = svc.post(f"/calibrations/{sid}/poses", json=simulated_poses(12)[0])
    assert r.status_code == 201, r.text
    return f"/calibrations/{sid}/poses/{r.json()['index']}"


def _region(svc: Service) -> int:
    r = svc.post("/regions", json=FAR_REGION)
    assert r.status_code == 201, r.text
    return r.json()["id"]


def _registration(svc: Service) -> int:
    r = svc.post("/registrations", json=REGISTRATION)
    assert r.status_code == 201, r.text
    return r.json()["id"]


def _delete_all_regions(svc: Service) -> None:
    for reg in svc.get("/regions").json():
        assert svc.delete(f"/regions/{reg['id']}").status_code == 204


def _in_mode(svc: Service, how: str, mode: str) -> None:
    r = svc.post(how)
    assert r.status_code == 200 and r.json()["mode"] == mode, r.text


def _then(f, path: str):
    def setup(svc: Service) -> str:
        f(svc)
        return path

    return setup


def _pointer_calibrated(svc: Service) -> None:
    if not svc.get("/pointer").json()["calibrated"]:
        r = svc.post("/pointer/pivot", json={"poses": 4})
        assert r.status_code == 200, r.text


FAR_REGION = {"name": "far", "kind": "sphere", "params": {"centre": [0, 0, 9000], "radius": 1}}
# A tetrahedron as an ASCII STL (a bone model), and a registration of four fiducials onto themselves.
TETRA = [[0, 0, 0], [40, 0, 0], [0, 40, 0], [0, 0, 40]]
TETRA_STL = (
    "solid t\n"
    + "".join(
        "facet normal 0 0 0\nouter loop\n"
        + "".join(f"vertex {x} {y} {z}\n" for x, y, z in (TETRA[i] for i in f))
        + "endloop\nendfacet\n"
        for f in ((0, 2, 1), (0, 1, 3), (0, 3, 2), (1, 2, 3))
    )
    + "endsolid t\n"
).encode()
REGISTRATION = {"model_fiducials": TETRA, "measured_fiducials": TETRA, "fle_mm": 0.2}
STANDBY = Service.to_standby


def _solvable(suffix: str) -> Callable[[Service], str]:
    return lambda s: f"/calibrations/{s.state['solvable']}{suffix}"


MUTATIONS: dict[tuple[str, str], Mutation] = {
    ("POST", "/mode/estop"): Mutation("estop", "POST", 200, lambda s: "/mode/estop", cleanup=STANDBY),
    ("POST", "/mode"): Mutation("mode", "POST", 200, lambda s: "/mode", {"target": "standby"}),
    ("POST", "/mode/takeover"): Mutation("takeover", "POST", 200, lambda s: "/mode/takeover", cleanup=STANDBY),
    ("POST", "/mode/release"): Mutation(
        "takeover",
        "POST",
        200,
        _then(lambda s: _in_mode(s, "/mode/takeover", "tele_surgical"), "/mode/release"),
        cleanup=STANDBY,
    ),
    ("POST", "/mode/reset"): Mutation(
        "reset", "POST", 200, _then(lambda s: _in_mode(s, "/mode/estop", "fault"), "/mode/reset"), cleanup=STANDBY
    ),
    ("POST", "/alarms/acknowledge"): Mutation("acknowledge", "POST", 200, lambda s: "/alarms/acknowledge"),
    ("POST", "/calibrations"): Mutation("calibrate", "POST", 201, lambda s: "/calibrations"),
    ("DELETE", "/calibrations/{sid}"): Mutation(
        "calibrate", "DELETE", 204, lambda s: f"/calibrations/{s.new_session()}"
    ),
    ("POST", "/calibrations/{sid}/poses"): Mutation(
        "calibrate", "POST", 201, lambda s: f"/calibrations/{s.state['scratch']}/poses", simulated_poses(12)[1]
    ),
    ("PATCH", "/calibrations/{sid}/poses/{index}"): Mutation(
        "calibrate", "PATCH", 200, _pose_in_scratch, {"excluded": True}
    ),
    ("DELETE", "/calibrations/{sid}/poses/{index}"): Mutation("calibrate", "DELETE", 204, _pose_in_scratch),
    ("POST", "/calibrations/{sid}/solve"): Mutation("calibrate", "POST", 200, _solvable("/solve")),
    ("POST", "/calibrations/{sid}/activate"): Mutation("calibrate", "POST", 200, _solvable("/activate")),
    # In standby a capture refuses with 409 before it moves anything: the role check passed.
    ("POST", "/calibrations/{sid}/capture"): Mutation("calibrate", "POST", 409, _solvable("/capture")),
    # Any reader may choose what the shared 3D scene shows; without a viewer (tests) it is 409.
    ("PUT", "/viewer/selection"): Mutation(
        "view", "PUT", 409, lambda s: "/viewer/selection", {"session": EMPTY_SESSION, "index": 0}
    ),
    ("DELETE", "/viewer/selection"): Mutation("view", "DELETE", 204, lambda s: "/viewer/selection"),
    ("PUT", "/viewer/registration"): Mutation("view", "PUT", 409, lambda s: "/viewer/registration", {"id": 1}),
    ("DELETE", "/viewer/registration"): Mutation("view", "DELETE", 204, lambda s: "/viewer/registration"),
    ("POST", "/regions"): Mutation(
        "regions", "POST", 201, lambda s: "/regions", FAR_REGION, cleanup=_delete_all_regions
    ),
    ("DELETE", "/regions/{rid}"): Mutation(
        "regions", "DELETE", 204, lambda s: f"/regions/{_region(s)}", cleanup=_delete_all_regions
    ),
    ("POST", "/models"): Mutation("register", "POST", 201, lambda s: "/models?filename=tetra.stl", content=TETRA_STL),
    ("POST", "/registrations"): Mutation("register", "POST", 201, lambda s: "/registrations", REGISTRATION),
    ("POST", "/registrations/{reg_id}/accept"): Mutation(
        "register", "POST", 200, lambda s: f"/registrations/{_registration(s)}/accept"
    ),
    ("POST", "/registrations/{reg_id}/reject"): Mutation(
        "register", "POST", 200, lambda s: f"/registrations/{_registration(s)}/reject"
    ),
    ("POST", "/pointer/pivot"): Mutation("pointer", "POST", 200, lambda s: "/pointer/pivot", {"poses": 4}),
    # Digitising needs a pivot calibration (made by the pivot's own role runs, or here as admin).
    ("POST", "/pointer/digitise"): Mutation(
        "pointer", "POST", 200, _then(_pointer_calibrated, "/pointer/digitise"), {"frames": 1}
    ),
    ("POST", "/sim/pointer"): Mutation(
        "pointer", "POST", 200, lambda s: "/sim/pointer", {"touch_camera_mm": [0.0, 0.0, 800.0]}
    ),
    # Past the role check, a path whose points coincide is the core's 422; an unknown task a 404;
    # teleoperation outside tele_surgical a 409.
    ("POST", "/tasks"): Mutation(
        "tasks", "POST", 422, lambda s: "/tasks", {"frame": "camera", "points": [[0, 0, 800], [0, 0, 800]]}
    ),
    ("POST", "/tasks/{task_id}/start"): Mutation("tasks", "POST", 404, lambda s: "/tasks/999999/start"),
    ("POST", "/tasks/{task_id}/pause"): Mutation("tasks", "POST", 404, lambda s: "/tasks/999999/pause"),
    ("POST", "/tasks/{task_id}/abort"): Mutation("tasks", "POST", 404, lambda s: "/tasks/999999/abort"),
    ("POST", "/teleop"): Mutation("takeover", "POST", 409, lambda s: "/teleop", {"seq": 0, "deadman": False}),
    ("PUT", "/teleop/scale"): Mutation("takeover", "PUT", 409, lambda s: "/teleop/scale", {"scale": 0.5}),
    # A ticket opens what its token may read (the event stream, the viewer's page): any role.
    ("POST", "/tickets"): Mutation("read", "POST", 201, lambda s: "/tickets", {"purpose": "events"}),
}
ADMIN_GETS = {"/sim/truth": "sim_truth"}  # GETs that need more than "read": their action


def _run(svc: Service, m: Mutation, role: str, permissions_change: Callable[[], object] = lambda: None):
    """Set up as admin, send as ``role`` (with the table changed only for the send), clean up."""
    path = m.setup(svc)
    with pytest.MonkeyPatch.context() as mp:
        permissions_change(mp)
        r = m.send(svc, path, svc.auth(role))
    if r.status_code < 300:
        m.cleanup(svc)
    else:
        svc.to_standby()
        _delete_all_regions(svc)
    return r


@pytest.fixture(scope="module")
def svc(service) -> Service:
    """The module's service with a scratch session and a solved one (activate needs a result)."""
    service.state = {"scratch": service.new_session(), "solvable": service.new_session(simulated_poses(12))}
    r = service.post(f"/calibrations/{service.state['solvable']}/solve")
    assert r.status_code == 200, r.text
    r = service.post("/models", params={"filename": "tetra.stl"}, content=TETRA_STL)
    assert r.status_code == 201, r.text
    service.state["model"] = r.json()["id"]
    service.state["registration"] = _registration(service)
    assert (
        service.post(f"/registrations/{service.state['registration']}/accept").status_code == 200
    )  # GET /registration
    # A planned task (GET /tasks/{id} and its trace): the calibration in force, a short path at the tool.
    assert service.post(f"/calibrations/{service.state['solvable']}/activate").status_code == 200
    tool = service.get("/tool").json()["position_mm"]
    path = [tool, [tool[0] + 5.0, tool[1], tool[2]]]
    r = service.post("/tasks", json={"frame": "camera", "points": path})
    assert r.status_code == 201, r.text
    service.state["task"] = r.json()["id"]
    return service


def _route_key(path: str) -> str:
    return path.removeprefix(API)


def test_every_mutating_route_is_in_the_matrix_and_every_action_is_exercised(svc):
    routes = {(m, _route_key(path)) for m, path in svc.operations() if m != "GET"}
    assert routes == set(MUTATIONS), f"unmapped: {routes - set(MUTATIONS)}, stale: {set(MUTATIONS) - routes}"
    actions = {m.action for m in MUTATIONS.values()}
    assert actions <= set(PERMISSIONS)
    # "read" and "sim_truth" (GET /sim/truth) are the actions of GETs (and "read" of POST /tickets).
    assert actions - {"read"} == set(PERMISSIONS) - {"read", *ADMIN_GETS.values()}, "every action has an endpoint"


@pytest.mark.parametrize("role", ROLES)
@pytest.mark.parametrize("endpoint", list(MUTATIONS), ids=" ".join)
def test_role_matrix(svc, endpoint, role):
    m = MUTATIONS[endpoint]
    r = _run(svc, m, role, lambda mp: None)
    if role in PERMISSIONS[m.action]:
        assert r.status_code == m.success, f"{role} on {endpoint}: {r.status_code} {r.text}"
    else:
        assert r.status_code == 403, f"{role} on {endpoint}: {r.status_code} {r.text}"
        needs = ", ".join(sorted(PERMISSIONS[m.action]))
        assert r.json()["detail"] == f"role '{role}' may not {m.action.replace('_', ' ')} (needs {needs})"


def _get_paths(svc: Service) -> list[str]:
    sid = svc.state["solvable"]
    rid = _region(svc)
    values = {
        "sid": sid,
        "index": "0",
        "rid": str(rid),
        "model_id": str(svc.state["model"]),
        "reg_id": str(svc.state["registration"]),
        "task_id": str(svc.state["task"]),
    }
    out = []
    for method, path in svc.operations():
        if method == "GET" and path != API + "/health":
            out.append(re.sub(r"{(\w+)}", lambda mm: values[mm.group(1)], path))
    return out


@pytest.mark.parametrize("role", ROLES)
def test_every_get_is_open_to_every_role_that_may_read(svc, role):
    assert role in PERMISSIONS["read"]
    try:
        paths = _get_paths(svc)
        assert len(paths) >= 15
        for path in paths:
            r = svc.client.get(path, headers=svc.auth(role))
            action = ADMIN_GETS.get(path.removeprefix(API))
            expected = 200 if action is None or role in PERMISSIONS[action] else 403
            assert r.status_code == expected, f"{role} GET {path}: {r.status_code} {r.text[:300]}"
    finally:
        _delete_all_regions(svc)


def test_estop_is_accepted_from_every_role(svc):
    assert PERMISSIONS["estop"] == frozenset(ROLES)
    for role in ROLES:
        r = svc.post("/mode/estop", role=role)
        assert r.status_code == 200 and r.json()["mode"] == "fault"
        recent = svc.get("/audit", params={"offset": svc.get("/audit").json()["total"] - 10}).json()["entries"]
        assert any(e["event"] == "estop" and e["actor"] == svc.actor(role) and e["to"] == "fault" for e in recent)
        svc.to_standby()


@pytest.mark.parametrize("action", sorted(PERMISSIONS))
def test_each_endpoint_checks_its_own_action(svc, action):
    """With the roles of ``action`` emptied in the table (for the request only), the endpoints
    mapped to it refuse even admin (403 naming the action); the others still let admin through.
    ``read`` is every GET's action: emptied, every GET refuses and no mutation is affected."""
    problems = []
    for endpoint, m in MUTATIONS.items():
        r = _run(svc, m, "admin", lambda mp: mp.setitem(PERMISSIONS, action, frozenset()))
        if m.action == action and (r.status_code != 403 or f"may not {action}" not in r.json()["detail"]):
            problems.append(f"{' '.join(endpoint)} does not check '{action}': {r.status_code} {r.text[:150]}")
        if m.action != action and r.status_code != m.success:
            problems.append(f"{' '.join(endpoint)} with '{action}' emptied: {r.status_code} {r.text[:150]}")
    if action == "read":
        paths = _get_paths(svc)
        with pytest.MonkeyPatch.context() as mp:
            mp.setitem(PERMISSIONS, "read", frozenset())
            codes = {path: svc.client.get(path, headers=svc.auth("admin")).status_code for path in paths}
        _delete_all_regions(svc)
        problems += [f"GET {path} with 'read' emptied: {code}" for path, code in codes.items() if code != 403]
    assert not problems, "\n".join(problems)


# ------------------------------------------------------------------------------------- 401
def _all_paths(svc: Service) -> list[tuple[str, str]]:
    values = {"sid": EMPTY_SESSION, "index": "0", "rid": "1", "model_id": "1", "reg_id": "1", "task_id": "1"}
    out = []
    for method, path in svc.operations():
        if path != API + "/health":
            out.append((method, re.sub(r"{(\w+)}", lambda mm: values[mm.group(1)], path)))
    return out


BAD_AUTH = {
    "no header": lambda tok: {},
    "empty bearer": lambda tok: {"Authorization": "Bearer "},
    "no scheme": lambda tok: {"Authorization": tok},
    "basic scheme": lambda tok: {"Authorization": "Basic dXNlcjpwYXNz"},
    "token with trailing junk": lambda tok: {"Authorization": f"Bearer {tok} x"},
    "wrong token": lambda tok: {"Authorization": "Bearer hc_" + "A" * 43},
    "oversized token": lambda tok: {"Authorization": "Bearer " + "A" * 5000},
}


@pytest.mark.parametrize("how", list(BAD_AUTH))
def test_401_on_every_endpoint_but_health(svc, how):
    mode = svc.mode()
    paths = _all_paths(svc)
    assert len(paths) >= 30
    for method, path in paths:
        r = svc.client.request(method, path, headers=BAD_AUTH[how](svc.tokens["admin"]))
        assert r.status_code == 401, f"{how}: {method} {path} answered {r.status_code} {r.text[:200]}"
        assert r.headers.get("www-authenticate") == "Bearer"
    assert svc.mode() == mode  # nothing happened (an unauthenticated e-stop included)
    assert svc.client.get(API + "/health", headers=BAD_AUTH[how](svc.tokens["admin"])).status_code == 200
