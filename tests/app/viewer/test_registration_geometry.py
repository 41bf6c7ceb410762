"""What the 3D scene draws of a registration of the patient's anatomy (app.viewer.geometry):
the bone placed at T_camera_model, fiducial residuals, surface distances, predicted-TRE spheres,
check points, graded colours. The payloads are the REST answer's shape, built from the real core
(calib_core.anatomy.register) on the simulated patient.

Tolerances: 1e-9 mm where the same point is computed two ways in float64 (values ~1000 mm).
"""

from __future__ import annotations

import numpy as np
import pytest

from app.viewer.geometry import (
    EXCLUDED_COLOR,
    MM,
    RESIDUAL_STOPS,
    TRE_MIN_RADIUS_MM,
    graded_colors,
    registration_drawing,
    registration_thresholds,
    registration_view,
    tre_scale,
)
from calib_core.anatomy import register
from calib_core.anatomy.paired import transform_points
from calib_core.anatomy.phantom import Patient, bone_mesh

TOL_MM = 1e-9


@pytest.fixture(scope="module")
def patient() -> Patient:
    # A coarse bone (1.6k triangles): the same shape, built in ~1 s, as every test here needs.
    return Patient(mesh=bone_mesh(rings=20, segments=21, max_edge_mm=None))


def _payload(patient: Patient, *, excluded=(), fle_mm=None, seed=0, surface: int = 0) -> dict:
    """``POST /registrations``' answer for noisy digitised fiducials (one of them 3 mm off),
    the three targets and two check points, as the service builds it."""
    rng = np.random.default_rng(seed)
    X = patient.fiducials_model
    Y = patient.fiducials_camera + rng.normal(0, 0.2, X.shape)
    Y[1] += [3.0, 0.0, 0.0]  # a mislocalised fiducial
    keep = [i for i in range(len(X)) if i not in excluded]
    names = [f"screw {i}" for i in range(len(X))]
    reg = register(X[keep], Y[keep], targets=patient.targets_model, fle_mm=fle_mm, names=[names[i] for i in keep])
    out = reg.to_json()
    T = reg.T_camera_model
    check_model = X[:2] + [5.0, 5.0, 0.0]
    check_meas = transform_points(patient.T_camera_model, check_model) + rng.normal(0, 0.2, (2, 3))
    pred = transform_points(T, check_model)
    out |= {
        "id": 1,
        "state": "proposed",
        "excluded": list(excluded),
        "fiducials": {"model": X.tolist(), "measured": Y.tolist(), "names": names},
        "check_points": [
            {
                "name": f"check {k}",
                "error_mm": float(np.linalg.norm(pred[k] - check_meas[k])),
                "measured_camera": check_meas[k].tolist(),
                "predicted_camera": pred[k].tolist(),
            }
            for k in range(2)
        ],
    }
    if surface:
        out["surface_points"] = transform_points(T, patient.surface_points_model(surface, rng)).tolist()
    return out


def _homogeneous(T: np.ndarray, P: np.ndarray) -> np.ndarray:
    """T·p with p in homogeneous coordinates: the other way to place points."""
    return (T @ np.column_stack([P, np.ones(len(P))]).T).T[:, :3]


# ------------------------------------------------------------------------------------ colours
def test_graded_colours_are_monotone_in_the_length_and_hit_their_stops():
    lengths = np.linspace(0.0, 3.0, 301)
    c = graded_colors(lengths, 0.5, 1.5).astype(int)
    assert c.dtype == np.int64 and graded_colors(lengths, 0.5, 1.5).dtype == np.uint8
    assert np.all(np.diff(c[:, 0]) >= 0) and np.all(np.diff(c[:, 1]) <= 0)  # redder, less green, never back
    assert c[0, 0] < c[-1, 0] and c[0, 1] > c[-1, 1]  # and it does change
    green, amber, red = RESIDUAL_STOPS
    np.testing.assert_array_equal(
        graded_colors(np.array([0.0, 0.5, 1.0, 1.5, 9.0]), 0.5, 1.5), [green, green, amber, red, red]
    )


def test_thresholds_follow_the_fle_when_it_is_known():
    assert registration_thresholds(0.3) == (0.3, 0.6)
    assert registration_thresholds(None) == (0.5, 1.0)
    assert registration_thresholds(float("nan")) == (0.5, 1.0)
    assert registration_thresholds(0.0) == (0.5, 1.0)
    # A 0.5 mm residual is amber under a 0.3 mm FLE, green under the default scale.
    assert graded_colors(np.array([0.5]), *registration_thresholds(0.3))[0, 0] > 0
    np.testing.assert_array_equal(graded_colors(np.array([0.5]), *registration_thresholds(None))[0], RESIDUAL_STOPS[0])


def test_tre_scale_makes_every_sphere_visible_with_one_factor():
    assert tre_scale([3.0, 5.0]) == 1
    assert tre_scale([]) == 1
    s = tre_scale([0.31, 0.9, 2.4])
    assert 0.31 * s >= TRE_MIN_RADIUS_MM
    assert 0.31 * s / 2.5 < TRE_MIN_RADIUS_MM  # the next smaller factor of 1-2-5 would not do
    assert tre_scale([1e-6]) == 1000  # capped


# ------------------------------------------------------------------------------- the drawing
def test_the_bone_is_placed_at_T_camera_model(patient):
    p = _payload(patient)
    V, F = np.asarray(patient.mesh.vertices), np.asarray(patient.mesh.faces)
    d = registration_drawing(p, V, F)
    T = np.asarray(p["T_camera_model"])
    np.testing.assert_allclose(d.mesh_vertices, _homogeneous(T, V), atol=TOL_MM)
    np.testing.assert_array_equal(d.mesh_faces, F)
    # Near the truth (a registration, not the identity): the placed bone is where the patient is.
    truth = _homogeneous(patient.T_camera_model, V)
    assert np.abs(d.mesh_vertices - truth).max() < 5.0
    assert np.abs(d.mesh_vertices - V).max() > 100.0
    assert registration_drawing(p).mesh_vertices is None  # no mesh: none drawn


def test_fiducial_residuals_are_the_registrations_and_coloured_by_length(patient):
    p = _payload(patient, fle_mm=0.3)
    d = registration_drawing(p)
    T = np.asarray(p["T_camera_model"])
    np.testing.assert_allclose(d.fiducials_predicted, _homogeneous(T, np.asarray(p["fiducials"]["model"])), atol=TOL_MM)
    np.testing.assert_allclose(d.fiducial_errors_mm, p["residuals_mm"], atol=1e-9)  # the core's own numbers
    assert d.thresholds_mm == (0.3, 0.6)
    order = np.argsort(d.fiducial_errors_mm)
    c = d.fiducial_colors[order].astype(int)
    assert np.all(np.diff(c[:, 0]) >= 0) and np.all(np.diff(c[:, 1]) <= 0)
    assert np.argmax(d.fiducial_errors_mm) == 1  # the 3 mm one is the worst, and drawn red
    np.testing.assert_array_equal(d.fiducial_colors[1], RESIDUAL_STOPS[2])
    assert d.fiducial_names == [f"screw {i}" for i in range(6)]


def test_an_excluded_fiducial_is_grey_and_still_measured(patient):
    p = _payload(patient, excluded=(1,))
    d = registration_drawing(p)
    assert d.excluded.tolist() == [False, True, False, False, False, False]
    np.testing.assert_array_equal(d.fiducial_colors[1], EXCLUDED_COLOR)
    # Left out of the fit, its error under the fit is the ~3 mm it is off; the others' are the fit's residuals.
    assert 2.0 < d.fiducial_errors_mm[1] < 4.0
    np.testing.assert_allclose(np.delete(d.fiducial_errors_mm, 1), p["residuals_mm"], atol=1e-9)
    assert registration_drawing(_payload(patient)).fiducial_errors_mm[0] != d.fiducial_errors_mm[0]  # a re-fit


def test_targets_are_spheres_of_the_predicted_tre_scaled_alike(patient):
    p = _payload(patient, fle_mm=0.25)
    d = registration_drawing(p)
    assert [t.name for t in d.targets] == ["near", "mid", "far"]
    T = np.asarray(p["T_camera_model"])
    for t in d.targets:
        assert t.rms_mm == p["predicted_tre_mm"][t.name]
        assert t.radius_mm == pytest.approx(t.rms_mm * d.tre_scale)
        np.testing.assert_allclose(t.centre, _homogeneous(T, patient.targets_model[t.name][None])[0], atol=1e-9)
    assert min(t.radius_mm for t in d.targets) >= TRE_MIN_RADIUS_MM
    assert d.targets[0].radius_mm < d.targets[2].radius_mm  # far from the fiducials, a larger sphere


def test_check_points_draw_their_errors(patient):
    p = _payload(patient)
    d = registration_drawing(p)
    assert d.check_names == ["check 0", "check 1"]
    np.testing.assert_allclose(d.check_errors_mm, [c["error_mm"] for c in p["check_points"]], atol=1e-12)
    np.testing.assert_allclose(d.check_measured, [c["measured_camera"] for c in p["check_points"]], atol=0)


def test_surface_distances_are_measured_to_the_placed_mesh_when_missing(patient):
    """Points at known heights above the placed mesh's faces: the distances drawn are those heights."""
    V, F = np.asarray(patient.mesh.vertices), np.asarray(patient.mesh.faces)
    p = _payload(patient)
    T = np.asarray(p["T_camera_model"])
    faces = np.random.default_rng(3).choice(len(F), 12, replace=False)
    tri = V[F[faces]]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    heights = np.linspace(0.0, 0.6, 12)
    on_model = (
        tri.mean(axis=1) + np.sign(np.einsum("ij,ij->i", normal, tri.mean(axis=1))[:, None]) * normal * heights[:, None]
    )
    p["surface_points"] = transform_points(T, on_model).tolist()
    d = registration_drawing(p, V, F)
    np.testing.assert_allclose(d.surface_distances_mm, heights, atol=1e-6)
    order = np.argsort(d.surface_distances_mm)
    assert np.all(np.diff(d.surface_colors[order, 0].astype(int)) >= 0)
    # Given by the service, the distances are drawn as given.
    p["surface_distances_mm"] = (heights + 1.0).tolist()
    np.testing.assert_allclose(registration_drawing(p, V, F).surface_distances_mm, heights + 1.0)


def test_the_view_frames_the_bone(patient):
    V, F = np.asarray(patient.mesh.vertices), np.asarray(patient.mesh.faces)
    d = registration_drawing(_payload(patient), V, F)
    position, look_at = registration_view(d, np.radians(50), np.array([0.0, -1.0, 0.0]))
    pts = np.vstack([d.mesh_vertices, d.fiducials_measured, d.fiducials_predicted]) * MM  # what is drawn
    np.testing.assert_allclose(look_at, 0.5 * (pts.min(axis=0) + pts.max(axis=0)), atol=1e-12)
    rays = pts - position
    axis = (look_at - position) / np.linalg.norm(look_at - position)
    cos = rays @ axis / np.linalg.norm(rays, axis=1)
    assert cos.min() > np.cos(np.radians(25))  # every point inside the field of view
    assert np.linalg.norm(position - look_at) < 1.0  # close to the bone (m), not the whole room
    # From the stereo camera's side (the robot stands beyond the patient): nearer the camera's origin.
    assert np.linalg.norm(position) < np.linalg.norm(look_at) - 0.1
    away = (look_at - position) / np.linalg.norm(look_at - position)
    assert away @ (look_at / np.linalg.norm(look_at)) > np.cos(np.radians(20))


def test_the_view_keeps_the_robot_behind_the_bone(patient):
    d = registration_drawing(_payload(patient))
    up = np.array([0.0, 0.0, 1.0])
    base = transform_points(patient.T_camera_model, np.zeros((1, 3)))[0] * MM + [0.1, 0.05, -0.04]  # beside it
    position, look_at = registration_view(d, np.radians(50), up, avoid=base)
    to_base = base - look_at
    to_eye = position - look_at
    # Seen from the side of the base-to-bone line, a little away from the base (horizontally): the
    # base is off the line of sight, and not between the eye and the bone.
    h = lambda v: v - (v @ up) * up  # noqa: E731
    cos = h(to_eye) @ h(to_base) / (np.linalg.norm(h(to_eye)) * np.linalg.norm(h(to_base)))
    assert -0.7 < cos < 0.0
    sight = -to_eye / np.linalg.norm(to_eye)
    assert np.linalg.norm(np.cross(sight, base - position)) > 0.05  # the base 5 cm or more off the line of sight


@pytest.mark.parametrize(
    "mend, match",
    [
        (lambda p: p.pop("fiducials"), "lacks"),
        (lambda p: p.__setitem__("T_camera_model", (2 * np.eye(4)).tolist()), "rigid"),
        (lambda p: p["fiducials"]["measured"].pop(), r"\(6, 3\)"),
        (lambda p: p["fiducials"]["model"][0].__setitem__(0, float("nan")), "non-finite"),
        (lambda p: p.__setitem__("excluded", [6]), "not a fiducial index"),
        (lambda p: p.__setitem__("surface_points", [[0, 0]]), "surface_points"),
    ],
    ids=["no-fiducials", "scaled", "unequal", "nan", "excluded-range", "surface-shape"],
)
def test_a_payload_it_cannot_draw_is_refused(patient, mend, match):
    p = _payload(patient)
    mend(p)
    with pytest.raises(ValueError, match=match):
        registration_drawing(p)


def test_faces_outside_the_vertices_are_refused(patient):
    V = np.asarray(patient.mesh.vertices)
    with pytest.raises(ValueError, match="faces"):
        registration_drawing(_payload(patient), V, np.array([[0, 1, len(V)]]))
