"""Regions in the bone model's frame: placed by the registration in force, never ignored without one."""

from __future__ import annotations

import numpy as np
import pytest

from app.supervisor import Box, Capsule, Mesh, RegistrationInForce, Sphere
from app.supervisor.regions import icosphere
from app.supervisor.table import Mode
from calib_core.se3 import exp_se3

from .test_supervisor import UNIT, Rig

T_CAMERA_MODEL = exp_se3(np.array([30.0, -200.0, 750.0, 0.4, -1.1, 0.7]))


@pytest.mark.parametrize(
    "region",
    [
        Sphere(np.array([1.0, 2.0, 3.0]), 5.0),
        Box(np.array([4.0, -2.0, 1.0]), np.array([3.0, 5.0, 2.0]), exp_se3(np.r_[0, 0, 0, 0.3, 0.2, -0.4])[:3, :3]),
        Capsule(np.array([0.0, 0.0, 0.0]), np.array([10.0, 5.0, 0.0]), 2.0),
        icosphere([2.0, 0.0, -1.0], 6.0, 1),
    ],
    ids=lambda r: type(r).__name__,
)
def test_a_transformed_region_keeps_every_distance(region):
    """``transformed(T)`` is a rigid motion: the distance of ``T p`` from the moved region is that of ``p``."""
    moved = region.transformed(T_CAMERA_MODEL)
    assert type(moved) is type(region) and moved.name == region.name
    pts = np.random.default_rng(0).normal(scale=8.0, size=(40, 3))
    for p in pts:
        q = T_CAMERA_MODEL[:3, :3] @ p + T_CAMERA_MODEL[:3, 3]
        assert moved.distance(q) == pytest.approx(region.distance(p), abs=1e-9)
        np.testing.assert_allclose(
            moved.nearest_point(q), T_CAMERA_MODEL[:3, :3] @ region.nearest_point(p) + T_CAMERA_MODEL[:3, 3], atol=1e-9
        )
    assert isinstance(moved, Mesh) is isinstance(region, Mesh)


def _model_sphere(rig: Rig, T: np.ndarray, distance_mm: float) -> Sphere:
    """A sphere (model frame) whose surface is ``distance_mm`` from the tool once placed by ``T``."""
    placed = rig.sphere_at(distance_mm, name="nerve")
    Ti = np.linalg.inv(T)
    return Sphere(Ti[:3, :3] @ placed.centre + Ti[:3, 3], placed.radius, "nerve")


def test_an_unplaceable_region_makes_the_clearance_unknown_and_refuses_active():
    rig = Rig()
    rig.sup.set_regions([], [_model_sphere(rig, T_CAMERA_MODEL, 100.0)])
    g = rig.sup.guard_values(entering=True)
    assert g["clear_of_regions"] is False and g["distance_mm"] is None and g["unplaced_regions"] == ["nerve"]
    assert rig.sup.clearance().risk == "unknown" and rig.sup.clearance().speed_limit_mm_s == 0.0
    out = rig.sup.request("active")
    assert not out.accepted and "clear_of_regions" in out.reason

    rig.sup.set_registration(RegistrationInForce(T_CAMERA_MODEL, "r1"), actor="dr")
    g = rig.sup.guard_values(entering=True)
    assert g["clear_of_regions"] is True and g["distance_mm"] == pytest.approx(100.0) and g["unplaced_regions"] == []
    assert rig.sup.audit.entries()[-1]["event"] == "registration_accepted"
    assert rig.sup.request("active").accepted and rig.sup.mode is Mode.ACTIVE

    # A registration that places the region onto the tool: the next tick leaves active.
    shifted = T_CAMERA_MODEL.copy()
    shifted[:3, 3] -= UNIT * 95.0
    rig.sup.set_registration(RegistrationInForce(shifted, "r2"))
    rig.sup.tick()
    assert rig.sup.mode is Mode.STANDBY


def test_withdrawing_the_registration_leaves_active_with_an_alarm():
    rig = Rig()
    rig.sup.set_registration(RegistrationInForce(T_CAMERA_MODEL, "r1"))
    rig.enter(Mode.ACTIVE)
    out = rig.sup.set_registration(None, actor="dr")
    assert out.accepted and rig.sup.mode is Mode.STANDBY and rig.sup.alarms[-1].name == "registration_withdrawn"
    e = rig.sup.audit.entries()[-1]
    assert (e["event"], e["actor"], e["from"], e["to"]) == ("registration_withdrawn", "dr", "active", "standby")
    with pytest.raises(ValueError):
        rig.sup.set_registration(RegistrationInForce(np.full((4, 4), np.nan), "bad"))
